"""RingCheckpointer: what it writes, what it gives back, and what it refuses."""

from __future__ import annotations

import json

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import LazyMemmapStorage, LazyTensorStorage

from torchrl_pref import RingCheckpointer
from torchrl_pref.data.integrity import IntegrityError
from torchrl_pref.data.ring_checkpoint import INDEX

FRAME = (3, 8, 8)
STEP_BYTES = 3 * 8 * 8 + 8 + 4  # pixels (uint8) + write id (int64) + reward (float32)


def steps(first: int, n: int) -> TensorDict:
    """Writes ``first .. first + n - 1``; every entry says which write it is."""
    ids = torch.arange(first, first + n)
    return TensorDict(
        {
            "pixels": (ids % 251).to(torch.uint8).view(-1, 1, 1, 1).expand(-1, *FRAME).clone(),
            "write": ids,
            ("next", "reward"): ids.float().unsqueeze(-1) / 10,
        },
        batch_size=[n],
    )


class Ring:
    """A storage filled as a round-robin writer fills it, with its write count."""

    def __init__(self, capacity: int, storage=None):
        self.capacity = capacity
        self.storage = storage if storage is not None else LazyTensorStorage(capacity)
        self.written = 0

    def extend(self, n: int) -> None:
        writes = torch.arange(self.written, self.written + n)
        data = steps(self.written, n)
        keep = writes >= self.written + n - self.capacity  # the last `capacity` of them
        self.storage.set(writes[keep] % self.capacity, data[keep])
        self.written += n


def live(storage, capacity: int, written: int) -> TensorDict:
    return storage.get(torch.arange(min(written, capacity)))


def segment_bytes(directory) -> int:
    return sum(f.stat().st_size for f in directory.rglob("*.bin"))


@pytest.mark.parametrize("storage", ["memory", "memmap"])
def test_random_saves_and_loads_give_back_the_live_window_slot_for_slot(tmp_path, storage):
    capacity = 50
    make = (
        (lambda: LazyTensorStorage(capacity))
        if storage == "memory"
        else (lambda: LazyMemmapStorage(capacity, scratch_dir=tmp_path / "scratch"))
    )
    ring = Ring(capacity, make())
    rings = RingCheckpointer(tmp_path / "segments", capacity, mutable_keys=[("next", "reward")])
    generator = torch.Generator().manual_seed(0)
    for save in range(12):
        ring.extend(int(torch.randint(1, 40, (), generator=generator)))
        rings.save(ring.storage, ring.written, tmp_path / f"ckpt{save}")
        rings.prune([tmp_path / f"ckpt{save}", tmp_path / f"ckpt{save - 1}"])
        restored = make() if storage == "memory" else LazyTensorStorage(capacity)
        written = RingCheckpointer(tmp_path / "segments", capacity).load(
            restored, tmp_path / f"ckpt{save}"
        )
        assert written == ring.written
        expect = live(ring.storage, capacity, ring.written)
        assert (live(restored, capacity, written) == expect).all()
        assert len(restored) == min(ring.written, capacity)
    # the oldest checkpoint no longer kept lost its segments; the last two still load
    with pytest.raises(IntegrityError, match="is missing"):
        rings.verify(tmp_path / "ckpt0")
    rings.verify(tmp_path / "ckpt10")


def test_a_save_writes_the_steps_added_since_the_last_not_the_capacity(tmp_path):
    capacity = 10_000
    ring = Ring(capacity)
    rings = RingCheckpointer(tmp_path / "segments", capacity)
    for added in (1000, 100, 1, 3000):
        before = segment_bytes(tmp_path / "segments") if added != 1000 else 0
        ring.extend(added)
        rings.save(ring.storage, ring.written, tmp_path / "ckpt")
        assert segment_bytes(tmp_path / "segments") - before == added * STEP_BYTES
    assert (tmp_path / "ckpt" / "index.json").stat().st_size < 2000


def test_the_disk_holds_the_window_and_the_steps_since_the_oldest_checkpoint_kept(tmp_path):
    capacity = 100
    ring = Ring(capacity)
    rings = RingCheckpointer(tmp_path / "segments", capacity)
    for save in range(20):
        ring.extend(30)
        rings.save(ring.storage, ring.written, tmp_path / f"ckpt{save}")
        rings.prune([tmp_path / f"ckpt{save}", tmp_path / f"ckpt{save - 1}"])
        # segments end on a save's boundary: at most one extra segment beyond the window
        assert segment_bytes(tmp_path / "segments") <= (capacity + 2 * 30) * STEP_BYTES


def test_mutable_entries_are_saved_as_they_are_now(tmp_path):
    ring = Ring(20)
    rings = RingCheckpointer(tmp_path / "segments", 20, mutable_keys=[("next", "reward")])
    ring.extend(30)
    rings.save(ring.storage, ring.written, tmp_path / "a")
    ring.storage.get(slice(0, 20)).get(("next", "reward")).fill_(-1.0)  # relabelled in place
    rings.save(ring.storage, ring.written, tmp_path / "b")
    for name, value in (("a", None), ("b", -1.0)):
        restored = LazyTensorStorage(20)
        RingCheckpointer(tmp_path / "segments", 20).load(restored, tmp_path / name)
        reward = restored.get(torch.arange(20))["next", "reward"]
        if value is None:
            assert torch.equal(
                reward, restored.get(torch.arange(20))["write"].float()[:, None] / 10
            )
        else:
            assert (reward == value).all()


def test_a_checkpoint_without_new_steps_writes_no_segment(tmp_path):
    ring = Ring(20)
    rings = RingCheckpointer(tmp_path / "segments", 20)
    ring.extend(5)
    rings.save(ring.storage, ring.written, tmp_path / "a")
    rings.save(ring.storage, ring.written, tmp_path / "b")
    assert len(list((tmp_path / "segments").iterdir())) == 1
    empty = RingCheckpointer(tmp_path / "empty", 20)
    empty.save(LazyTensorStorage(20), 0, tmp_path / "c")
    assert empty.load(LazyTensorStorage(20), tmp_path / "c") == 0


def saved(tmp_path, capacity=20, writes=(15, 10)):
    ring = Ring(capacity)
    rings = RingCheckpointer(tmp_path / "segments", capacity, mutable_keys=["write"])
    for n in writes:
        ring.extend(n)
        rings.save(ring.storage, ring.written, tmp_path / "ckpt")
    return rings, sorted((tmp_path / "segments").iterdir())


def test_damaged_segments_are_named_before_anything_is_read(tmp_path):
    rings, segments = saved(tmp_path)
    data = segments[-1] / "0.bin"
    raw = bytearray(data.read_bytes())
    raw[5] ^= 0xFF
    data.write_bytes(bytes(raw))
    storage = LazyTensorStorage(20)
    with pytest.raises(IntegrityError, match=r"0\.bin differs from what was written"):
        rings.load(storage, tmp_path / "ckpt")
    assert len(storage) == 0
    data.write_bytes(bytes(raw[:7]))
    with pytest.raises(IntegrityError, match=r"0\.bin has 7 bytes"):
        rings.verify(tmp_path / "ckpt")


def test_a_missing_segment_or_a_damaged_index_is_named(tmp_path):
    rings, segments = saved(tmp_path)
    index_path = tmp_path / "ckpt" / "index.json"
    index = json.loads(index_path.read_text())
    for spoil, match in [
        (lambda i: i["segments"].pop(0), "does not follow|end at write"),
        (lambda i: i.update(written=99), "end at write"),
        (lambda i: i["segments"][0].update(name="../../etc"), "does not follow"),
        (lambda i: i["mutable"][0].update(dtype="object"), "not a valid index"),
        (lambda i: i.pop("segments"), "not a valid index"),
    ]:
        damaged = json.loads(json.dumps(index))
        spoil(damaged)
        index_path.write_text(json.dumps(damaged))
        with pytest.raises(IntegrityError, match=match):
            rings.verify(tmp_path / "ckpt")
    index_path.write_text("{")
    with pytest.raises(IntegrityError, match="not a valid index"):
        rings.verify(tmp_path / "ckpt")
    index_path.write_text(json.dumps(index))
    rings.verify(tmp_path / "ckpt")
    (tmp_path / "ckpt" / "mutable" / "0.bin").write_bytes(b"")
    with pytest.raises(IntegrityError, match=r"mutable/0\.bin is missing or does not hold 20"):
        rings.verify(tmp_path / "ckpt")
    for segment in segments:
        for f in segment.iterdir():
            f.unlink()
        segment.rmdir()
    with pytest.raises(IntegrityError, match="is missing"):
        rings.verify(tmp_path / "ckpt")


def test_refusals_name_what_is_wrong(tmp_path):
    rings, _ = saved(tmp_path)
    ring = Ring(20)
    ring.extend(3)
    with pytest.raises(ValueError, match="behind the last checkpoint's 25"):
        rings.save(ring.storage, 3, tmp_path / "x")
    with pytest.raises(ValueError, match="holds 3 steps, but 30 writes"):
        rings.save(ring.storage, 30, tmp_path / "x")
    with pytest.raises(ValueError, match="ring of 20 slots, not 30"):
        RingCheckpointer(tmp_path / "segments", 30).verify(tmp_path / "ckpt")
    with pytest.raises(ValueError, match="empty storage; this one holds 3"):
        rings.load(ring.storage, tmp_path / "ckpt")
    with pytest.raises(ValueError, match="capacity must be >= 1"):
        RingCheckpointer(tmp_path, 0)
    odd = LazyTensorStorage(4)
    odd.set(torch.arange(2), TensorDict(c=torch.zeros(2, dtype=torch.complex64), batch_size=[2]))
    with pytest.raises(TypeError, match=r"entry 'c' has dtype torch\.complex64"):
        RingCheckpointer(tmp_path / "odd", 4).save(odd, 2, tmp_path / "odd_ckpt")


def test_prune_removes_unfinished_and_unnamed_segments_only(tmp_path):
    rings, segments = saved(tmp_path)
    (tmp_path / "segments" / "000000000099-000000000100-deadbeef.tmp").mkdir()
    (tmp_path / "segments" / "000000000100-000000000101-cafef00d").mkdir()
    (tmp_path / "segments" / "notes").mkdir()  # not a segment's name: never deleted
    rings.prune([tmp_path / "ckpt"])
    assert sorted((tmp_path / "segments").iterdir()) == sorted(
        [*segments, tmp_path / "segments" / "notes"]
    )


def test_prune_never_follows_a_planted_link(tmp_path):
    rings, _ = saved(tmp_path)
    outside = tmp_path / "outside"
    (outside / "keep").mkdir(parents=True)
    link = tmp_path / "segments" / "000000000099-000000000100-deadbeef"
    link.symlink_to(outside, target_is_directory=True)
    rings.prune([tmp_path / "ckpt"])
    assert (outside / "keep").is_dir()


def test_a_linked_segments_directory_is_refused(tmp_path):
    outside = tmp_path / "outside"
    (outside / "000000000000-000000000001-00000000").mkdir(parents=True)
    run = tmp_path / "run"
    run.mkdir()
    (run / "segments").symlink_to(outside, target_is_directory=True)
    storage = LazyTensorStorage(4)
    storage.set(torch.arange(2), TensorDict(x=torch.zeros(2), batch_size=[2]))
    rings = RingCheckpointer(run / "segments", 4, root=run)
    with pytest.raises(IntegrityError, match="segments is a symbolic link"):
        rings.save(storage, 2, run / "ckpt")
    with pytest.raises(IntegrityError, match="symbolic link"):
        rings.prune([])
    assert sorted(p.name for p in outside.iterdir()) == ["000000000000-000000000001-00000000"]


def test_an_index_cannot_name_a_path(tmp_path):
    rings, _ = saved(tmp_path)
    index = json.loads((tmp_path / "ckpt" / INDEX).read_text())
    index["segments"][0]["name"] = ".."
    (tmp_path / "ckpt" / INDEX).write_text(json.dumps(index))
    with pytest.raises(IntegrityError, match="does not follow"):
        rings.verify(tmp_path / "ckpt")
