"""A hostile run directory: every file the package reads from a run, damaged seven ways.

A run directory (checkpoints and their stores, the preference buffer, the labelling
database and query archive, an episode cache, a saved reward model) is built once with
the package's own writers. Then, for every file and directory in it, one at a time:
truncated, one byte flipped, replaced by a pickle that would create a marker file,
replaced by a symlink to a directory outside the run, moved outside and linked back (the
bytes intact), deleted, replaced by a dangling link (to a name outside, which writing
through it would create). Each damaged copy is opened as a resume opens it and written
once more, as the resumed run writes (a checkpoint that prunes, labels appended, a round
published, an episode cached, the reward model saved again). Every case must leave no
marker, change nothing outside the run (hashed), and give either what was saved (the
newest or the previous checkpoint: a verified fallback) or an error that names the
damaged file.

The recipe's own files get the same through a resume (one small run, then a resume of a
copy with a link planted at one of them): each link is refused by name before anything is
written (``test_a_resume_writes_through_no_link_planted_in_its_run``).
"""

from __future__ import annotations

import atexit
import hashlib
import os
import pickle
import re
import shutil
import tempfile
from pathlib import Path

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import TensorDictReplayBuffer

from tests._synthetic import extend_both, numbered_steps, plant_link, sac_and_trajectory_stores
from torchrl_pref import PreferenceBuffer, RewardEnsemble, TrajectoryStore
from torchrl_pref.checkpoints import RunCheckpoints
from torchrl_pref.data.integrity import IntegrityError, write_manifest
from torchrl_pref.labelling.clips import QueryArchive
from torchrl_pref.labelling.db import LabelDB
from torchrl_pref.studies import EpisodeCache

# a fallback to the previous checkpoint warns, as it should: the outcome is what is checked
pytestmark = pytest.mark.filterwarnings("ignore:not resuming from:UserWarning")

CAPACITY = 32
FRAME = (1, 8, 8)
MARKER = "pwned"


def steps(first: int, n: int) -> TensorDict:
    return numbered_steps(first, n, FRAME, episode=5, reward_scale=0.1)


def stores() -> tuple[TensorDictReplayBuffer, TrajectoryStore]:
    return sac_and_trajectory_stores(CAPACITY)


def extend(rb, store, first: int, n: int) -> None:
    extend_both(rb, store, steps(first, n))


def pairs(first: int, n: int) -> TensorDict:
    seq = torch.arange(first, first + n)
    pixels = (seq.view(n, 1, 1, 1, 1, 1) % 251).expand(n, 2, 3, *FRAME).to(torch.uint8)
    return TensorDict(
        segments=TensorDict(pixels=pixels.clone(), batch_size=[n, 2, 3]),
        label=(seq % 3).float() / 2,
        batch_size=[n],
    )


def build_run(run: Path) -> None:
    """A run as the package writes it: two checkpoints, labels, a human round, episodes."""
    rb, store = stores()
    checkpoints = RunCheckpoints(run, capacity=CAPACITY)
    for frames in (20, 45):  # the second wraps the rings; checkpoint.old holds the first
        extend(rb, store, rb.write_count, frames - rb.write_count)
        checkpoints.save({"frames": torch.tensor(frames)}, rb, store)
    PreferenceBuffer(run / "preferences", capacity=8).extend(pairs(0, 5))
    db = LabelDB(run / "human" / "labels.sqlite")
    db.publish(round_index=0, segment_ids=[(0, 10), (5, 15)], length=3)
    db.answer(db.next_query("ada").id, "ada", "left")
    db.close()
    QueryArchive(run / "human" / "queries").save_round(0, pairs(0, 2).select("segments"))
    cache = EpisodeCache(run / "episodes", {"domain": "toy"})
    for first in (0, 4):
        cache.append(episode_from(first), behaviour="random")
    reward_ensemble().save(run / "reward_model", stats=(0.5, 2.0))


def episode_from(first: int) -> TensorDict:
    return TensorDict(true_reward=torch.arange(first, first + 4.0), batch_size=[4])


def reward_ensemble() -> RewardEnsemble:
    torch.manual_seed(0)
    return RewardEnsemble(
        (3, 16, 16), num_members=2, encoder="drq", precision="float32", feature_dim=8, hidden_dim=8
    )


def open_checkpoints(run: Path):
    rb, store = stores()
    checkpoints = RunCheckpoints(run, capacity=CAPACITY)
    state = checkpoints.load(rb, store)
    frames = int(state["frames"])
    seen = rb[:]["observation"].squeeze(-1)
    # what a resume writes next: one more checkpoint, which prunes the stores' segments
    extend(rb, store, frames, 3)
    checkpoints.save({"frames": torch.tensor(frames + 3)}, rb, store)
    return frames, seen.tolist(), store.storage.get(torch.arange(len(store)))["pixels"].sum().item()


def open_preferences(run: Path):
    buffer = PreferenceBuffer(run / "preferences", root=run)
    buffer.extend(pairs(5, 2))  # the next round's labels
    return len(buffer), buffer[:]["label"].tolist(), buffer[:]["segments", "pixels"].sum().item()


def open_human(run: Path):
    from torchrl_pref import HumanTeacher

    teacher = HumanTeacher(run / "human", serve=False)
    try:
        pixels = teacher.archive.load_round(0)["segments", "pixels"].sum().item()
        labels = teacher.db.round_labels(0)
        # what the next round writes: its queries archived, then published
        teacher.archive.save_round(1, pairs(2, 2).select("segments"))
        teacher.db.publish(round_index=1, segment_ids=[(20, 30), (25, 35)], length=3)
        again = teacher.archive.load_round(1)["segments", "pixels"].sum().item()
        return labels, pixels, again
    finally:
        teacher.close()


def open_episodes(run: Path):
    cache = EpisodeCache(run / "episodes", {"domain": "toy"})
    episodes = [episode["true_reward"].tolist() for episode in cache.episodes()]
    cache.append(episode_from(8), behaviour="random")  # the fill goes on
    return episodes


def open_reward_model(run: Path):
    from torchrl_pref.modules.reward_file import load_reward_model

    ensemble, stats = load_reward_model(run / "reward_model")
    weights = sum(p.sum().item() for p in ensemble.parameters())
    ensemble.save(run / "reward_model", stats=stats)  # a resumed run saves it again
    return stats, weights


READERS = {
    "checkpoint": open_checkpoints,
    "preferences": open_preferences,
    "human": open_human,
    "episodes": open_episodes,
    "reward_model": open_reward_model,
}


def reader_of(relative: Path) -> str:
    top = relative.parts[0]
    if top in ("checkpoint", "checkpoint.old", "stores"):
        return "checkpoint"
    return top


def digest(root: Path, skip: Path) -> str:
    """Names, link targets and bytes of everything under ``root`` except ``skip``."""
    h = hashlib.sha256()
    for path in sorted(root.rglob("*")):
        if path == skip or skip in path.parents:
            continue
        h.update(str(path.relative_to(root)).encode())
        if path.is_symlink():
            h.update(os.readlink(path).encode())
        elif path.is_file():
            h.update(path.read_bytes())
    return h.hexdigest()


class Payload:
    """Unpickling it creates the marker file."""

    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self):
        return (Path.touch, (self.marker,))


def damage(path: Path, how: str, outside: Path, marker: Path) -> None:
    if how == "truncated":
        if path.is_dir():
            for child in path.iterdir():
                if child.is_dir() and not child.is_symlink():
                    shutil.rmtree(child)
                else:
                    child.unlink()
        else:
            os.truncate(path, path.stat().st_size // 2)
    elif how == "flipped":
        if path.is_dir():
            (path / "other.pickle").write_bytes(pickle.dumps(Payload(marker)))
        else:
            data = bytearray(path.read_bytes())
            if not data:
                data = bytearray(b"\0")
            data[len(data) // 2] ^= 0x01
            path.write_bytes(bytes(data))
    elif how == "pickle":
        if path.is_dir():
            shutil.rmtree(path)
            path.mkdir()
            (path / "other.pickle").write_bytes(pickle.dumps(Payload(marker)))
            (path / "meta.json").write_bytes(pickle.dumps(Payload(marker)))
        else:
            path.write_bytes(pickle.dumps({"frames": Payload(marker)}))
    elif how == "symlink":
        shutil.rmtree(path) if path.is_dir() else path.unlink()
        path.symlink_to(outside, target_is_directory=True)
    elif how == "relinked":  # the run's own bytes, moved outside and linked back
        moved = outside / "moved"
        shutil.move(path, moved)
        path.symlink_to(moved, target_is_directory=moved.is_dir())
    elif how == "deleted":
        shutil.rmtree(path) if path.is_dir() else path.unlink()
    elif how == "dangling":  # writing through it (O_CREAT) would create a file outside
        shutil.rmtree(path) if path.is_dir() else path.unlink()
        path.symlink_to(outside / "dangling")
    else:
        raise AssertionError(how)


DAMAGES = ("truncated", "flipped", "pickle", "symlink", "relinked", "deleted", "dangling")


def without_transient_files(run: Path) -> None:
    """SQLite's WAL and shared-memory files come and go with connections: not part of a run."""
    for extra in (run / "human").glob("labels.sqlite-*"):
        extra.unlink()


def stable_name(path: str) -> str:
    """``path`` with the segments' random suffix as ``*``: the same in every process that
    collects the tests (pytest-xdist's workers must agree on the test ids)."""
    return re.sub(r"(\d{12}-\d{12})-[0-9a-f]{8}", r"\1-*", path)


# Built once at collection: the segments' names carry a random suffix, so the cases
# (one per path) must come from the very run the tests damage copies of.
TEMPLATE = Path(tempfile.mkdtemp(prefix="torchrl_pref-hostile-")) / "run"
atexit.register(shutil.rmtree, TEMPLATE.parent, ignore_errors=True)
build_run(TEMPLATE)
without_transient_files(TEMPLATE)
# The cache's own directory, like a run's, may be a link (a data disk): not a case.
CASES = [
    (str(p.relative_to(TEMPLATE)), how)
    for p in sorted(TEMPLATE.rglob("*"), key=lambda p: stable_name(str(p)))
    for how in DAMAGES
    if not (p.relative_to(TEMPLATE).as_posix() == "episodes" and how in ("symlink", "relinked"))
]


@pytest.fixture(scope="module")
def template(tmp_path_factory):
    """The saved run, what each reader gets from it, and what a fallback gets."""
    probe = tmp_path_factory.mktemp("probe") / "run"
    shutil.copytree(TEMPLATE, probe, symlinks=True)
    clean = {name: read(probe) for name, read in READERS.items()}
    shutil.rmtree(probe)
    shutil.copytree(TEMPLATE, probe, symlinks=True)
    shutil.rmtree(probe / "checkpoint")
    previous = open_checkpoints(probe)
    yield TEMPLATE, clean, previous
    shutil.rmtree(TEMPLATE.parent, ignore_errors=True)


def names(relative: Path) -> list[str]:
    """What an error about ``relative`` may name: the file, or a directory holding it."""
    return [relative.name, *(p.name for p in relative.parents if p.name)]


@pytest.mark.parametrize(
    ("relative", "how"), CASES, ids=[f"{stable_name(r)}:{h}" for r, h in CASES]
)
def test_a_damaged_run_file_gives_what_was_saved_or_an_error_naming_it(
    template, tmp_path, relative, how, monkeypatch
):
    # what is written, not its durability (the kill batteries' subject): without fsync the
    # ~500 cases take a seventh of the time on this disk (a reward model's save: 0.3 s)
    monkeypatch.setattr(os, "fsync", lambda fd: None)
    source, clean, previous = template
    root = tmp_path
    run, outside = root / "run", root / "outside"
    shutil.copytree(source, run, symlinks=True)
    outside.mkdir()
    (outside / "keep.txt").write_text("not the run's")
    (outside / "000000000000-000000000020-00000000").mkdir()  # named like a segment
    marker = root / MARKER
    relative = Path(relative)
    damage(run / relative, how, outside, marker)
    before = digest(root, skip=run)
    outcomes = {}
    for name, read in READERS.items():
        try:
            outcomes[name] = read(run)
        except Exception as err:  # the message is what is checked
            outcomes[name] = err
    assert not marker.exists(), "a file of the run ran code"
    assert digest(root, skip=run) == before, "something outside the run changed"
    damaged = reader_of(relative)
    for name, outcome in outcomes.items():
        if name != damaged:
            assert not isinstance(outcome, Exception), f"{name} failed: {outcome!r}"
            assert outcome == clean[name], name
        elif isinstance(outcome, Exception):
            message = str(outcome)
            assert any(n in message for n in names(relative)), (
                f"{type(outcome).__name__} does not name {relative}: {message}"
            )
        else:
            # the previous checkpoint, whole; a cache that lost its last episodes renders them again
            fallback = name == "checkpoint" and outcome == previous
            shorter = name == "episodes" and outcome == clean[name][: len(outcome)]
            assert outcome == clean[name] or fallback or shorter, outcome


# ------------------------------------------------------------ the recipe, resumed
#: What a resume of the recipe writes, and how a link is planted there: the file's bytes
#: moved outside and linked back, or (a name written only for a moment) a dangling link.
RECIPE_LINKS = {
    "config.yaml": "relinked",
    "summary.yaml": "relinked",
    "evaluations.csv": "relinked",
    "queries": "relinked",
    "videos": "relinked",
    "reward_model": "relinked",
    "logs/pebble_aug/scalars/train/alpha.csv": "relinked",
    "preferences/meta.json.tmp": "dangling",
    "summary.yaml.tmp": "dangling",
}
# a round left for the resume (16 of 24 labels at frame 300), and its final video
RECIPE_RUN = ["pebble.max_feedback=24", "eval.video=true"]


@pytest.fixture(scope="module")
def recipe_run(tmp_path_factory):
    """One small run of the recipe, stopped at frame 300 with a checkpoint."""
    from tests.recipes.test_pebble_aug import run_recipe

    return run_recipe(tmp_path_factory.mktemp("recipe"), *RECIPE_RUN, "collector.total_frames=300")


def resume_recipe(run_dir: Path) -> None:
    """``resume=run_dir`` to frame 400 (another round, the final evaluation and its video,
    the reward model, the summary), in this process: a refusal comes before any env."""
    from tests.recipes.test_pebble_aug import train_in_process

    train_in_process(*RECIPE_RUN, f"resume={run_dir}")


def resume_outcome(tmp_path: Path, run: Path) -> tuple[IntegrityError | None, bool, bool]:
    """Resume ``run``: its refusal (or None), whether nothing outside it changed and whether
    nothing inside it changed."""
    before, inside = digest(tmp_path, skip=run), digest(run, skip=run / "none")
    refused = None
    try:
        resume_recipe(run)
    except IntegrityError as err:
        refused = err
    return refused, digest(tmp_path, skip=run) == before, digest(run, skip=run / "none") == inside


@pytest.mark.parametrize("relative", sorted(RECIPE_LINKS))
def test_a_resume_writes_through_no_link_planted_in_its_run(recipe_run, tmp_path, relative):
    """Measured before: the resume wrote through every one of these links (the labels' new
    meta.json, the config, the evaluations, the clips, the video, the model, the logs and the
    summary all landed outside the run)."""
    run, outside = tmp_path / "run", tmp_path / "outside"
    shutil.copytree(recipe_run, run, symlinks=True)
    outside.mkdir()
    assert (run / relative).exists() or RECIPE_LINKS[relative] == "dangling", relative
    plant_link(run / relative, RECIPE_LINKS[relative], outside)
    refused, outside_kept, inside_kept = resume_outcome(tmp_path, run)
    assert outside_kept, "the resume wrote outside the run"
    assert refused is not None and str(run / relative) in str(refused), refused
    assert inside_kept, "the resume wrote before it refused"


def test_a_checkpoint_s_logger_state_cannot_send_the_logs_outside_the_run(recipe_run, tmp_path):
    """The CSV logger's name comes back from ``checkpoint/state.pt`` on resume: an absolute
    one joined under ``run_dir/logs`` is that path. Measured before: every scalar of the
    resumed run went to it."""
    run, outside = tmp_path / "run", tmp_path / "outside"
    shutil.copytree(recipe_run, run, symlinks=True)
    outside.mkdir()
    state = torch.load(run / "checkpoint" / "state.pt", weights_only=True)
    state["logger"]["exp_name"] = str(outside / "logs")
    torch.save(state, run / "checkpoint" / "state.pt")
    write_manifest(run / "checkpoint")  # a checkpoint that verifies
    refused, outside_kept, inside_kept = resume_outcome(tmp_path, run)
    assert outside_kept, "the resume logged outside the run"
    assert refused is not None and repr(str(outside / "logs")) in str(refused), refused
    assert inside_kept
