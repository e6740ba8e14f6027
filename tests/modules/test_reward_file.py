"""Tests of torchrl_pref.modules.reward_file: a saved reward model is old or new after any
kill, finite and of the dtypes it was built with, and every damaged file is named."""

from __future__ import annotations

import json
import os
import pickle
import signal
import time
from pathlib import Path

import pytest
import torch

from tests import _processes as processes
from tests import _writers as writers
from torchrl_pref.data.integrity import IntegrityError, write_manifest
from torchrl_pref.modules.reward_file import load_reward_model

STATS = (0.5, 2.0)


@pytest.fixture
def ensemble():
    torch.manual_seed(0)
    return writers.small_reward_ensemble()


def previous_dir(path: Path) -> Path:
    """Where a save keeps the model it replaces (``reward_model.old``)."""
    return path.with_name(path.name + ".old")


def first_weight(ensemble) -> tuple[str, torch.nn.Parameter]:
    return next(iter(ensemble.named_parameters()))


def outside_digest(root: Path, skip: Path) -> dict[str, bytes]:
    return {
        str(p): p.read_bytes()
        for p in sorted(root.rglob("*"))
        if p.is_file() and not p.is_symlink() and skip not in p.parents
    }


# ------------------------------------------------------------------ non-finite weights


def test_a_diverged_model_is_not_saved_and_the_tensor_is_named(tmp_path, ensemble):
    """Measured before: a NaN weight was saved, and loaded back without a word."""
    ensemble.save(tmp_path / "model", stats=STATS)
    before = (tmp_path / "model" / "weights.pt").read_bytes()
    name, weight = first_weight(ensemble)
    kept = weight.detach().clone()
    with torch.no_grad():
        weight.copy_(kept.flatten().index_fill(0, torch.arange(3), float("nan")).view_as(kept))
    with pytest.raises(ValueError, match=rf"{name!r} holds 3 non-finite value\(s\)"):
        ensemble.save(tmp_path / "model", stats=STATS)
    assert (tmp_path / "model" / "weights.pt").read_bytes() == before  # the old one stays
    with torch.no_grad():
        weight.copy_(kept)
    for stats in [(float("nan"), 1.0), (0.0, float("inf")), (0.0, 0.0)]:
        with pytest.raises(ValueError, match=r"stats must be a finite \(offset, scale > 0\)"):
            ensemble.save(tmp_path / "model", stats=stats)
    assert (tmp_path / "model" / "weights.pt").read_bytes() == before


def test_a_model_recast_in_memory_is_not_saved(tmp_path, ensemble):
    ensemble.double()
    with pytest.raises(ValueError, match=r"is torch\.float64, but the net is constructed with"):
        ensemble.save(tmp_path / "model")
    assert not (tmp_path / "model").exists()


def resaved(path: Path, change) -> None:
    """``weights.pt`` rewritten by ``change(state)``, and a manifest that matches it."""
    state = torch.load(path / "weights.pt", weights_only=True)
    torch.save(change(state), path / "weights.pt")
    write_manifest(path)


def test_non_finite_or_recast_weights_are_not_loaded_and_the_tensor_is_named(tmp_path, ensemble):
    """Measured before: a NaN model loaded (and relabelled NaN); weights cast to int64
    loaded silently, cast back to float."""
    path = ensemble.save(tmp_path / "model", stats=STATS)
    name, _ = first_weight(ensemble)

    def nan(state):
        state[name] = state[name].clone().fill_(float("nan"))
        return state

    resaved(path, nan)
    count = first_weight(ensemble)[1].numel()
    with pytest.raises(IntegrityError, match=rf"weights\.pt: {name!r} holds {count} non-finite"):
        load_reward_model(path)
    path = ensemble.save(tmp_path / "int64", stats=STATS)
    resaved(path, lambda state: {k: v.long() for k, v in state.items()})
    with pytest.raises(IntegrityError, match=rf"weights\.pt: {name!r} is torch\.int64, but"):
        load_reward_model(path)


@pytest.mark.parametrize("stats", [[float("nan"), 1.0], [0.0, -1.0], ["a", 1.0], [1.0]])
def test_non_finite_stats_are_not_loaded(tmp_path, ensemble, stats):
    path = ensemble.save(tmp_path / "model", stats=STATS)
    config = json.loads((path / "config.json").read_text())
    config["stats"] = stats
    (path / "config.json").write_text(json.dumps(config))
    write_manifest(path)
    with pytest.raises(IntegrityError, match=r"config\.json: stats must be"):
        load_reward_model(path)


# ----------------------------------------------------------- damaged files, named


class Payload:
    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self):
        return (Path.touch, (self.marker,))


def truncate(path: Path, marker: Path) -> None:
    data = (path / "weights.pt").read_bytes()
    (path / "weights.pt").write_bytes(data[: len(data) // 2])
    write_manifest(path)


def empty(path: Path, marker: Path) -> None:
    (path / "weights.pt").write_bytes(b"")
    write_manifest(path)


def pickled(path: Path, marker: Path) -> None:
    (path / "weights.pt").write_bytes(pickle.dumps({"weight": Payload(marker)}, protocol=2))
    write_manifest(path)


def unlisted(path: Path, marker: Path) -> None:
    """A manifest that lists no file checks none: the weights behind it are truncated."""
    manifest = json.loads((path / "manifest.json").read_text())
    manifest["files"] = {}
    (path / "manifest.json").write_text(json.dumps(manifest))
    data = (path / "weights.pt").read_bytes()
    (path / "weights.pt").write_bytes(data[:100])


def no_kwargs(path: Path, marker: Path) -> None:
    config = json.loads((path / "config.json").read_text())
    del config["kwargs"]
    (path / "config.json").write_text(json.dumps(config))
    write_manifest(path)


DAMAGES = {
    "truncated": (truncate, r"weights\.pt cannot be read as the model's weights"),
    "emptied": (empty, r"weights\.pt cannot be read as the model's weights"),
    "pickle": (pickled, r"weights\.pt cannot be read as the model's weights"),
    "unlisted": (unlisted, r"manifest\.json lists no config\.json"),
    "no kwargs": (no_kwargs, r"config\.json has no constructor arguments"),
}


@pytest.mark.parametrize("damage", sorted(DAMAGES))
def test_damaged_model_files_raise_an_integrity_error_naming_the_file(tmp_path, ensemble, damage):
    """Measured before: torch's own errors (PytorchStreamReader failed reading zip archive,
    EOFError, UnpicklingError: Weights only load failed) and a KeyError for the config."""
    path = ensemble.save(tmp_path / "model", stats=STATS)
    marker = tmp_path / "pwned"
    change, message = DAMAGES[damage]
    change(path, marker)
    with pytest.raises(IntegrityError, match=message):
        load_reward_model(path)
    assert not marker.exists()


# ----------------------------------------------------------- old or new, never neither


def test_a_link_at_the_model_directory_is_refused(tmp_path, ensemble):
    """The model is a directory of its own; a link there (or at its .old) is refused before
    anything is written, and nothing outside changes."""
    outside = tmp_path / "outside"
    outside.mkdir()
    (outside / "keep.txt").write_text("not the model's")
    path = ensemble.save(tmp_path / "run" / "reward_model")
    for link in (path, previous_dir(path)):
        moved = outside / link.name
        if link.exists():
            os.replace(link, moved)
        link.symlink_to(moved, target_is_directory=True)
        before = outside_digest(tmp_path, skip=tmp_path / "run")
        with pytest.raises(IntegrityError, match=rf"{link} is a symbolic link"):
            ensemble.save(path, stats=STATS)
        assert outside_digest(tmp_path, skip=tmp_path / "run") == before
        link.unlink()
        if moved.exists():
            os.replace(moved, link)


def test_a_save_refuses_a_directory_holding_other_files(tmp_path, ensemble):
    """A save replaces the directory whole: it never takes a run directory with it."""
    (tmp_path / "run").mkdir()
    (tmp_path / "run" / "summary.yaml").write_text("frames: 400\n")
    with pytest.raises(ValueError, match=r"holds files other than a reward model's"):
        ensemble.save(tmp_path / "run")
    assert (tmp_path / "run" / "summary.yaml").read_text() == "frames: 400\n"


def test_a_save_killed_between_its_renames_leaves_the_previous_model(tmp_path, ensemble):
    """The state a kill between the two renames leaves: the old model as ``.old``, the new
    one in its temporary directory. The old one loads; the next save keeps it until its
    own model is in place, then removes it and the leftover."""
    path = writers.numbered_reward_model(ensemble, 1).save(tmp_path / "model", stats=(1.0, 1.0))
    writers.numbered_reward_model(ensemble, 2).save(tmp_path / "new", stats=(2.0, 1.0))
    os.replace(path, previous_dir(path))
    os.replace(tmp_path / "new", tmp_path / ".model.tmp-killed")
    loaded, stats = load_reward_model(path)
    assert stats == (1.0, 1.0) and first_weight(loaded)[1].flatten()[0].item() == 1.0
    writers.numbered_reward_model(ensemble, 3).save(path, stats=(3.0, 1.0))
    assert load_reward_model(path)[1] == (3.0, 1.0)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["model"]


def committed(log: Path) -> list[int]:
    return [int(x) for x in log.read_text().split()] if log.exists() else []


def test_sigkill_during_saves_leaves_the_old_or_the_new_model(tmp_path):
    """Twelve SIGKILLs at random moments of a writer that saves over and over: each time the
    directory loads, as the last save that returned or the one after it. Measured before:
    8 of 12 kills left neither (a manifest that no longer matched its files)."""
    path, log = tmp_path / "reward_model", tmp_path / "commits"
    generator = torch.Generator().manual_seed(0)
    for kill in range(12):
        first = 1000 * (kill + 1)
        ready = processes.ready_event()
        proc = processes.start(
            writers.save_reward_models_forever, str(path), first, str(log), ready
        )
        assert ready.wait(60)
        deadline = time.time() + 60
        while len([n for n in committed(log) if n >= first]) < 2 and time.time() < deadline:
            time.sleep(0.005)  # saving: now kill it at a random moment
        time.sleep(0.1 * torch.rand((), generator=generator).item())
        os.kill(proc.pid, signal.SIGKILL)
        proc.join()
        last = committed(log)[-1]
        loaded, stats = load_reward_model(path)
        assert stats[0] in (last, last + 1), (kill, stats, last)
        assert first_weight(loaded)[1].flatten()[0].item() == stats[0]  # its own weights
    # at most the model, the one before it and one save's temporary directory
    left = [p.name for p in tmp_path.iterdir() if p.name != "commits"]
    assert len(left) <= 3, left
    assert all(n in ("reward_model", "reward_model.old") or n.startswith(".reward_model.tmp-")
               for n in left), left  # fmt: skip
