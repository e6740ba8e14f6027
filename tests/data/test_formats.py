"""Tests of torchrl_pref.data.formats: every file the package writes carries its format
version, and a file of a newer format is refused naming both versions."""

from __future__ import annotations

import json
import sqlite3
from contextlib import nullcontext

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer

from tests.e2e.test_hostile_run_dir import extend, pairs, stores
from torchrl_pref import PreferenceBuffer, RewardEnsemble, TrajectoryStore
from torchrl_pref.checkpoints import RunCheckpoints
from torchrl_pref.data.formats import FORMAT_VERSIONS, versions
from torchrl_pref.data.integrity import IntegrityError, write_manifest
from torchrl_pref.labelling.clips import QueryArchive
from torchrl_pref.labelling.db import LabelDB

NEWER = 99


def bump(path, key="format_version"):
    content = json.loads(path.read_text())
    assert content[key] >= 1 and content["versions"] == versions()
    content[key] = NEWER
    path.write_text(json.dumps(content))


def preference_buffer(tmp_path):
    PreferenceBuffer(tmp_path / "prefs", capacity=4).extend(pairs(0, 2))
    bump(tmp_path / "prefs" / "meta.json")
    return lambda: PreferenceBuffer(tmp_path / "prefs"), "preference buffer"


def checkpoint(tmp_path, which):
    rb, store = stores()
    extend(rb, store, 0, 10)
    RunCheckpoints(tmp_path, capacity=32).save({"frames": torch.tensor(10)}, rb, store)
    path = tmp_path / "checkpoint"
    if which == "ring index":
        bump(path / "replay_buffer" / "index.json")
        write_manifest(path)  # as a newer version would have written it, consistently
    else:
        bump(path / "manifest.json")
    # the previous checkpoint is the fallback; without one the error is the newest's
    return lambda: RunCheckpoints(tmp_path, capacity=32).load(*stores()), which


def reward_model(tmp_path):
    path = RewardEnsemble((1, 36, 36), num_members=1).save(tmp_path / "model")
    bump(path / "config.json")
    write_manifest(path)
    return lambda: RewardEnsemble.load(path), "reward model"


def query_round(tmp_path):
    archive = QueryArchive(tmp_path / "queries")
    archive.save_round(0, pairs(0, 2).select("segments"))
    bump(tmp_path / "queries" / "round_00000.json")
    return lambda: QueryArchive(tmp_path / "queries").load_round(0), "query round digest"


def label_database(tmp_path):
    path = tmp_path / "labels.sqlite"
    LabelDB(path).close()
    with sqlite3.connect(path) as conn:
        assert conn.execute("PRAGMA user_version").fetchone() == (1,)
        conn.execute(f"PRAGMA user_version={NEWER}")
    return lambda: LabelDB(path), "label database"


@pytest.mark.parametrize(
    "make",
    [
        preference_buffer,
        lambda p: checkpoint(p, "ring index"),
        lambda p: checkpoint(p, "manifest"),
        reward_model,
        query_round,
        label_database,
    ],
    ids=["preference-buffer", "ring-index", "manifest", "reward-model", "query-round", "label-db"],
)
def test_a_file_of_a_newer_format_is_refused_naming_both_versions(tmp_path, make):
    open_it, kind = make(tmp_path)
    current = FORMAT_VERSIONS[kind]
    # a checkpoint warns as it falls back, and finds no previous one here
    warns = pytest.warns(UserWarning) if kind in ("ring index", "manifest") else nullcontext()
    with warns, pytest.raises(IntegrityError, match=rf"{kind} of format {NEWER}.*up to {current}"):
        open_it()


def test_older_formats_still_open(tmp_path):
    """Files written before versions: a 0.1.0 preference buffer (format 1) and a label
    database of format 0 open, the database migrated after a backup of it."""
    buffer = PreferenceBuffer(tmp_path / "prefs", capacity=4)
    buffer.extend(pairs(0, 2))
    meta = json.loads((tmp_path / "prefs" / "meta.json").read_text())
    del meta["format_version"], meta["versions"]
    (tmp_path / "prefs" / "meta.json").write_text(json.dumps(meta))
    assert len(PreferenceBuffer(tmp_path / "prefs")) == 2
    path = tmp_path / "labels.sqlite"
    LabelDB(path).close()
    with sqlite3.connect(path) as conn:  # back to a database of before sessions
        conn.execute("DROP TABLE leases")
        conn.execute("ALTER TABLE answers DROP COLUMN session")
        conn.execute("PRAGMA user_version=0")
    LabelDB(path).close()
    assert (tmp_path / "labels.sqlite.v0.bak").exists()
    with sqlite3.connect(path) as conn:
        assert conn.execute("PRAGMA user_version").fetchone() == (1,)
        assert "session" in {row[1] for row in conn.execute("PRAGMA table_info(answers)")}


def test_every_json_the_package_writes_carries_its_version(tmp_path):
    rb, store = TensorDictReplayBuffer(storage=LazyTensorStorage(8)), TrajectoryStore(8)
    data = TensorDict(
        {"pixels": torch.zeros(4, 1, 8, 8, dtype=torch.uint8), "is_init": torch.ones(4, 1).bool()},
        [4],
    )
    store.extend(data)
    rb.extend(TensorDict({("next", "reward"): torch.zeros(4, 1)}, [4]))
    RunCheckpoints(tmp_path / "run", capacity=8).save({"frames": torch.tensor(4)}, rb, store)
    PreferenceBuffer(tmp_path / "run" / "preferences", capacity=4).extend(pairs(0, 1))
    stamped = [
        tmp_path / "run" / "checkpoint" / "manifest.json",
        tmp_path / "run" / "checkpoint" / "replay_buffer" / "index.json",
        tmp_path / "run" / "checkpoint" / "trajectories" / "index.json",
        tmp_path / "run" / "preferences" / "meta.json",
    ]
    for path in stamped:
        content = json.loads(path.read_text())
        assert content["format_version"] >= 1, path
        assert set(content["versions"]) == {"torchrl_pref", "torch", "torchrl"}, path


def test_a_migration_backs_the_database_up_through_no_link(tmp_path):
    """The copy a migration makes first (``labels.sqlite.v0.bak``) is a file of its own.
    Measured before: SQLite followed a link planted at that name and wrote the copy of every
    answer outside the run."""
    outside = tmp_path / "outside"
    outside.mkdir()
    path = tmp_path / "human" / "labels.sqlite"
    LabelDB(path).close()
    with sqlite3.connect(path) as conn:  # a database of before sessions
        conn.execute("DROP TABLE leases")
        conn.execute("ALTER TABLE answers DROP COLUMN session")
        conn.execute("PRAGMA user_version=0")
    backup = path.with_name("labels.sqlite.v0.bak")
    backup.symlink_to(outside / "answers.sqlite")
    with pytest.raises(IntegrityError, match=rf"{backup} is a symbolic link"):
        LabelDB(path)
    assert list(outside.iterdir()) == []
    backup.unlink()
    LabelDB(path).close()  # migrated, after a copy of its own
    assert backup.is_file() and not backup.is_symlink()
    with sqlite3.connect(backup) as conn:
        assert conn.execute("PRAGMA user_version").fetchone() == (0,)
