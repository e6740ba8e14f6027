"""RunCheckpoints: a run resumes exactly, from what verifies, at the cost of the data."""

from __future__ import annotations

import json
import os
import pickle
import signal
import time

import pytest
import torch

from tests import _processes as processes
from tests import _writers as writers
from tests._writers import checkpoint_stores as stores
from tests._writers import collected, extend
from torchrl_pref.checkpoints import RunCheckpoints
from torchrl_pref.data.integrity import IntegrityError, write_manifest


def run_bytes(run_dir) -> int:
    return sum(f.stat().st_size for f in run_dir.rglob("*") if f.is_file())


def test_a_resumed_run_continues_as_the_uninterrupted_one(tmp_path):
    rb, store = stores(100)
    checkpoints = RunCheckpoints(tmp_path, capacity=100)
    extend(rb, store, 0, 130)  # wrapped
    rb.storage.get(slice(0, 100)).get(("next", "reward")).fill_(0.5)  # relabelled
    checkpoints.save({"frames": 130}, rb, store)
    resumed_rb, resumed_store = stores(100)
    assert RunCheckpoints(tmp_path, capacity=100).load(resumed_rb, resumed_store) == {"frames": 130}
    extend(rb, store, 130, 45)
    extend(resumed_rb, resumed_store, 130, 45)
    assert resumed_rb.write_count == rb.write_count == 175
    assert (resumed_rb.storage.get(slice(0, 100)) == rb.storage.get(slice(0, 100))).all()
    assert (
        resumed_store.storage.get(torch.arange(100)) == store.storage.get(torch.arange(100))
    ).all()
    assert resumed_store.state_dict().keys() == store.state_dict().keys()
    for split in ("train", "heldout"):
        generator = torch.Generator().manual_seed(1)
        a = store.sample_segments(20, 5, generator=generator, split=split)
        generator = torch.Generator().manual_seed(1)
        b = resumed_store.sample_segments(20, 5, generator=generator, split=split)
        assert torch.equal(a["pixels"], b["pixels"])


def test_checkpoint_bytes_follow_the_steps_added_not_the_capacity(tmp_path):
    capacity, step = 100_000, 3 * 16 * 16
    rb, store = stores(capacity)
    checkpoints = RunCheckpoints(tmp_path, capacity=capacity)
    before, first = 0, 0
    for added in (2000, 200, 2000):
        extend(rb, store, first, added)
        first += added
        checkpoints.save({"frames": first}, rb, store)
        written = run_bytes(tmp_path) - before
        before = run_bytes(tmp_path)
        frames = added * step
        # the frames added, plus the buffer's state rows, rewards and the store's index
        assert frames <= written <= 1.1 * frames + 60 * first + 20_000, (added, written)
    # a full dump of the same store writes its capacity
    store.dumps(tmp_path / "full")
    full = run_bytes(tmp_path / "full")
    assert full >= capacity * step and full > 20 * run_bytes(tmp_path / "stores")


def saved_twice(tmp_path):
    for first in (0, 100):  # two saves: checkpoint.old holds the first
        rb, store = stores(64)
        extend(rb, store, first, 20)
        RunCheckpoints(tmp_path, capacity=64).save({"run": {"frames": first}}, rb, store)
    return stores(64)


def test_a_damaged_checkpoint_falls_back_to_the_previous_one_saying_so(tmp_path, caplog):
    """Measured before: a replay-buffer memmap truncated to 16 bytes resumed silently, its
    observations read back as zeros; a truncated state.pt had no way back."""
    rb, store = saved_twice(tmp_path)
    index = json.loads((tmp_path / "checkpoint" / "replay_buffer" / "index.json").read_text())
    newest = tmp_path / "stores" / "replay_buffer" / index["segments"][-1]["name"]
    os.truncate(newest / "0.bin", 16)
    checkpoints = RunCheckpoints(tmp_path, capacity=64)
    with pytest.warns(UserWarning, match=r"not resuming from .*checkpoint: .*0\.bin has 16 bytes"):
        state = checkpoints.load(rb, store)
    assert state["run"]["frames"] == 0  # the previous save, whole
    assert torch.equal(rb[:]["observation"].squeeze(-1), torch.arange(20).float())
    assert "resuming from the previous checkpoint" in caplog.text
    # the next save replaces the damaged one and keeps the one resumed from
    extend(rb, store, 20, 5)
    checkpoints.save({"run": {"frames": 25}}, rb, store)
    old = torch.load(tmp_path / "checkpoint.old" / "state.pt", weights_only=True)
    assert old["run"]["frames"] == 0
    (tmp_path / "checkpoint.old" / "state.pt").write_bytes(b"PK\x03\x04")  # truncated zip
    (tmp_path / "checkpoint" / "manifest.json").unlink()
    rb, store = stores(64)
    with pytest.warns(UserWarning), pytest.raises(IntegrityError, match="no checkpoint"):
        RunCheckpoints(tmp_path, capacity=64).load(rb, store)


def test_load_refuses_a_pickle_even_with_a_matching_manifest(tmp_path):
    """An attacker can rewrite the manifest too: weights_only is what stops the code."""
    rb, store = saved_twice(tmp_path)
    marker = tmp_path / "pwned"

    class Payload:
        def __reduce__(self):
            return (os.system, (f"touch {marker}",))

    (tmp_path / "checkpoint" / "state.pt").write_bytes(pickle.dumps({"run": Payload()}))
    write_manifest(tmp_path / "checkpoint")
    with pytest.raises(RuntimeError, match="weights_only"):
        RunCheckpoints(tmp_path, capacity=64).load(rb, store)
    assert not marker.exists()


def legacy_checkpoint(run_dir, frames=30):
    """0.1.0 dumped both stores whole (``dumps``) under the checkpoint directory."""
    rb, store = stores(64)
    extend(rb, store, 0, frames)
    path = run_dir / "checkpoint"
    path.mkdir()
    torch.save({"frames": frames}, path / "state.pt")
    rb.dumps(path / "replay_buffer")
    store.dumps(path / "trajectories")
    write_manifest(path)
    return path


def test_a_checkpoint_of_version_0_1_0_is_refused_unless_trusted(tmp_path):
    legacy_checkpoint(tmp_path)
    with pytest.raises(IntegrityError, match=r"0\.1\.0.*unpickling.*trust_legacy=True"):
        RunCheckpoints(tmp_path, capacity=64).load(*stores(64))


def test_a_trusted_checkpoint_of_version_0_1_0_still_resumes(tmp_path):
    legacy_checkpoint(tmp_path)
    resumed_rb, resumed_store = stores(64)
    checkpoints = RunCheckpoints(tmp_path, capacity=64)
    assert checkpoints.load(resumed_rb, resumed_store, trust_legacy=True) == {"frames": 30}
    assert resumed_rb.write_count == 30 and resumed_store.num_written == 30
    extend(resumed_rb, resumed_store, 30, 10)
    RunCheckpoints(tmp_path, capacity=64).save({"frames": 40}, resumed_rb, resumed_store)


def test_the_state_must_not_use_the_key_the_checkpoint_adds(tmp_path):
    rb, store = stores(8)
    with pytest.raises(ValueError, match="'trajectory_store'"):
        RunCheckpoints(tmp_path, capacity=8).save({"trajectory_store": 1}, rb, store)


def commits(log) -> list[int]:
    return [int(x) for x in log.read_text().split()] if log.exists() else []


def test_sigkill_at_random_moments_loses_at_most_the_steps_since_the_last_checkpoint(tmp_path):
    capacity, batch = 6000, 500  # the ring wraps after 12 saves
    run, log = tmp_path / "run", tmp_path / "commits"
    generator = torch.Generator().manual_seed(0)
    for _ in range(8):
        before = len(commits(log))
        proc = processes.start(writers.checkpoint_forever, str(run), capacity, batch, str(log))
        deadline = time.time() + 120
        while len(commits(log)) < before + 2 and time.time() < deadline:
            time.sleep(0.01)  # started and saving: now kill it at a random moment
        time.sleep(0.5 * torch.rand((), generator=generator).item())
        os.kill(proc.pid, signal.SIGKILL)
        proc.join()
        committed = commits(log)
        rb, store = stores(capacity)
        frames = RunCheckpoints(run, capacity=capacity).load(rb, store)["frames"]
        # the last logged commit, or the one after it (killed between commit and log)
        assert frames in (committed[-1], committed[-1] + batch)
        expect = collected(0, frames)[-min(frames, capacity) :]
        slots = torch.arange(frames - len(expect), frames) % capacity
        assert torch.equal(rb.storage.get(slots)["observation"], expect["observation"])
        assert torch.equal(store.storage.get(slots)["pixels"], expect["pixels"])
        assert store.num_written == rb.write_count == frames
    assert committed[-1] > capacity  # the ring wrapped during the test
    segments = run_bytes(run / "stores" / "trajectories")
    # the window, the previous checkpoint's older steps, one unfinished segment
    assert segments <= (capacity + 3 * batch) * 3 * 16 * 16
