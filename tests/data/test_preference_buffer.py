"""Tests of torchrl_pref.data.preference_buffer (PreferenceBuffer)."""

from __future__ import annotations

import json
import os
import random
import re
import signal
import time
from pathlib import Path

import pytest
import torch
from tensordict import MemoryMappedTensor, TensorDict

from tests import _processes as processes
from tests import _writers as writers
from tests._synthetic import make_pairs, plant_link
from torchrl_pref import PreferenceBuffer
from torchrl_pref.data.integrity import IntegrityError

REPO = Path(__file__).resolve().parents[2]


def assert_intact(pairs: TensorDict) -> None:
    seq = pairs["seq"]
    expected = make_pairs(0, int(seq.max()) + 1)[seq]
    assert torch.equal(pairs["segments", "pixels"], expected["segments", "pixels"])
    assert torch.equal(pairs["label"], expected["label"])


def test_extend_sample_reopen(tmp_path):
    buffer = PreferenceBuffer(tmp_path / "prefs", capacity=50)
    buffer.extend(make_pairs(0, 10))
    buffer.extend(make_pairs(10, 5))
    assert len(buffer) == 15
    assert torch.equal(buffer[:]["seq"], torch.arange(15))
    sample = buffer.sample(32, generator=torch.Generator().manual_seed(0))
    assert sample.batch_size == (32,)
    assert_intact(sample)
    reopened = PreferenceBuffer(tmp_path / "prefs")
    assert len(reopened) == 15 and reopened.capacity == 50
    assert torch.equal(reopened[:]["seq"], torch.arange(15))
    assert_intact(reopened[:])


def test_frames_live_on_disk_not_in_ram(tmp_path):
    buffer = PreferenceBuffer(tmp_path, capacity=20)
    buffer.extend(make_pairs(0, 4))
    assert isinstance(buffer._storage._storage["segments", "pixels"], MemoryMappedTensor)
    assert sum(f.stat().st_size for f in tmp_path.rglob("*.memmap")) >= 21 * 2 * 3 * 3 * 8 * 8


def test_fifo_eviction(tmp_path):
    buffer = PreferenceBuffer(tmp_path, capacity=10)
    for start in range(0, 37, 4):
        buffer.extend(make_pairs(start, 4))
    assert len(buffer) == 10
    assert torch.equal(buffer[:]["seq"], torch.arange(30, 40))
    assert_intact(buffer[:])
    assert torch.equal(PreferenceBuffer(tmp_path)[:]["seq"], torch.arange(30, 40))


def test_bad_input(tmp_path):
    buffer = PreferenceBuffer(tmp_path, capacity=5)
    with pytest.raises(KeyError, match="label"):
        buffer.extend(make_pairs(0, 2).exclude("label"))
    with pytest.raises(ValueError, match=r"\[0, 1\]"):
        buffer.extend(make_pairs(0, 2).set("label", torch.tensor([0.0, 3.0])))
    with pytest.raises(ValueError, match="capacity 5"):
        buffer.extend(make_pairs(0, 6))
    buffer.extend(make_pairs(0, 2))
    with pytest.raises(KeyError, match="seq"):
        buffer.extend(make_pairs(2, 2).exclude("seq"))
    with pytest.raises(ValueError, match="capacity 5, not 7"):
        PreferenceBuffer(tmp_path, capacity=7)
    with pytest.raises(ValueError, match="pass an integer capacity"):
        PreferenceBuffer(tmp_path / "missing")
    with pytest.raises(RuntimeError, match="empty"):
        PreferenceBuffer(tmp_path / "new", capacity=3).sample(1)
    assert len(buffer) == 2  # failed appends wrote nothing


@pytest.mark.parametrize(
    "spoil, error, match",
    [
        (lambda td: td.set("label", torch.tensor([0.0, float("nan")])), ValueError, r"\[1\]"),
        (lambda td: td.set("label", torch.tensor([0, 1])), TypeError, "floating"),
        (lambda td: td.set("label", torch.tensor([0.0, 1.5])), ValueError, "positions"),
        (lambda td: make_pairs(4, 2, steps=5), ValueError, "pixels"),
        (lambda td: td.set("seq", td["seq"].float()), ValueError, "seq"),
    ],
)
def test_a_refused_append_to_a_full_buffer_evicts_nothing(tmp_path, spoil, error, match):
    """Validation comes first: a full buffer refusing an append keeps every committed pair."""
    buffer = PreferenceBuffer(tmp_path, capacity=4)
    buffer.extend(make_pairs(0, 4))
    with pytest.raises(error, match=match):
        buffer.extend(spoil(make_pairs(4, 2)))
    reopened = PreferenceBuffer(tmp_path)
    assert len(reopened) == 4 and reopened[:]["seq"].tolist() == [0, 1, 2, 3]
    assert_intact(reopened[:])


LOCKS = ["flock", "filelock"]  # filelock: what a machine without fcntl (Windows) locks with


@pytest.fixture(params=LOCKS)
def lock(request, monkeypatch):
    """Each lock the buffer can take, in this process and in the writers it starts."""
    if request.param == "filelock":
        from torchrl_pref.data import preference_buffer

        monkeypatch.setattr(preference_buffer, "fcntl", None)
    return request.param


def test_sigkill_at_random_moments_leaves_exactly_the_committed_pairs(tmp_path, lock):
    """Ten kills at random moments of a writer appending in a loop (each run resumes the last)."""
    path, log = str(tmp_path / "prefs"), tmp_path / "committed.log"
    delays = random.Random(0)
    reported = 0
    for _ in range(10):
        ready = processes.ready_event()
        proc = processes.start(writers.append_pairs_forever, path, str(log), ready, lock)
        assert ready.wait(120)
        time.sleep(delays.uniform(0.0, 0.4))
        os.kill(proc.pid, signal.SIGKILL)
        proc.join()
        lines = log.read_text().split()
        reported = int(lines[-1]) if lines else reported
        buffer = PreferenceBuffer(path)  # verifies every checksum
        pairs = buffer[:] if len(buffer) else None
        end = 0 if pairs is None else int(pairs["seq"][-1]) + 1
        # the last append either committed (and died before logging it) or left no trace
        assert end in (reported, reported + 3)
        if pairs is not None:
            assert torch.equal(pairs["seq"], torch.arange(max(0, end - 40), end))
            assert_intact(pairs)
    assert reported > 3


def test_two_processes_appending_to_one_buffer_lose_and_mix_nothing(tmp_path, lock):
    """Measured before the lock: 200 appends from two writers left 101 pairs, some with one
    writer's label and the other's pixels; on an empty directory one writer crashed."""
    path, go = str(tmp_path / "prefs"), processes.ready_event()
    procs = [
        processes.start(writers.append_hundred_pairs, path, first, go, lock) for first in (0, 1000)
    ]
    go.set()  # both are waiting at the start: released together
    for proc in procs:
        proc.join(120)
        assert proc.exitcode == 0
    pairs = PreferenceBuffer(path)[:]
    assert sorted(pairs["seq"].tolist()) == [*range(100), *range(1000, 1100)]
    assert_intact(pairs)


def test_a_reader_sees_appends_made_through_another_handle(tmp_path):
    reader = PreferenceBuffer(tmp_path, capacity=6)
    writer = PreferenceBuffer(tmp_path)
    writer.extend(make_pairs(0, 4))
    assert len(reader) == 4 and reader[:]["seq"].tolist() == [0, 1, 2, 3]
    reader.extend(make_pairs(4, 4))  # appends after the other handle's pairs, evicting
    assert writer[:]["seq"].tolist() == [2, 3, 4, 5, 6, 7]
    assert_intact(writer.sample(16))


def test_a_second_writer_waits_for_the_lock_then_times_out_naming_it(tmp_path, lock):
    from filelock import FileLock

    buffer = PreferenceBuffer(tmp_path, capacity=4, lock_timeout=0.2)
    # another process in the middle of an append (filelock takes flock where it exists)
    held = FileLock(tmp_path / "lock", is_singleton=False, preserve_lock_file=True)
    with held, pytest.raises(TimeoutError, match="lock stayed locked"):
        buffer.extend(make_pairs(0, 1))
    buffer.extend(make_pairs(0, 1))
    assert len(buffer) == 1
    assert (tmp_path / "lock").exists()  # the lock file stays: no writer locks a ghost


def test_the_package_imports_where_fcntl_does_not_exist(tmp_path):
    """As on Windows: ``import torchrl_pref`` and a buffer's round trip without fcntl."""
    code = (
        "import sys; sys.modules['fcntl'] = None\n"  # import fcntl raises ImportError
        "import torch, torchrl_pref\n"
        "from tests._synthetic import make_pairs\n"
        f"b = torchrl_pref.PreferenceBuffer({str(tmp_path)!r}, capacity=4)\n"
        "b.extend(make_pairs(0, 2)); assert len(b) == 2\n"
        "from torchrl_pref.data import preference_buffer; assert preference_buffer.fcntl is None\n"
    )
    import subprocess
    import sys

    root = Path(__file__).resolve().parents[2]
    done = subprocess.run([sys.executable, "-c", code], cwd=root, capture_output=True, text=True)
    assert done.returncode == 0, done.stderr


def committed(tmp_path) -> PreferenceBuffer:
    buffer = PreferenceBuffer(tmp_path, capacity=8)
    buffer.extend(make_pairs(0, 5))
    return buffer


def test_a_truncated_data_file_is_named_not_read_as_zeros(tmp_path):
    committed(tmp_path)
    label = tmp_path / "data" / "label.memmap"
    os.truncate(label, 8)
    with pytest.raises(IntegrityError, match=r"label\.memmap has 8 bytes"):
        PreferenceBuffer(tmp_path)
    assert label.stat().st_size == 8  # opening did not grow it back with zeros


@pytest.mark.parametrize("leaf", ["label.memmap", "segments/pixels.memmap", "seq.memmap"])
def test_overwritten_data_is_caught_by_the_pair_checksums(tmp_path, leaf):
    committed(tmp_path)
    path = tmp_path / "data" / leaf
    raw = bytearray(path.read_bytes())
    slot_bytes = len(raw) // json.loads((tmp_path / "meta.json").read_text())["slots"]
    raw[3 * slot_bytes] ^= 0xFF  # one byte of the pair at position 3
    path.write_bytes(bytes(raw))
    with pytest.raises(IntegrityError, match=r"position 3 .*CRC-32 mismatch"):
        PreferenceBuffer(tmp_path)
    unverified = PreferenceBuffer(tmp_path, verify=False)  # opt-out reads it back as it is
    with pytest.raises(IntegrityError, match="position 3"):
        unverified.verify()


@pytest.mark.parametrize(
    "content, match",
    [
        ("", "not a preference buffer's metadata"),
        ("{garbage", "not a preference buffer's metadata"),
        ('{"capacity": 8, "start": 4, "end": 2}', "impossible counters"),
        ('{"capacity": 2, "start": 0, "end": 5, "data": "x"}', "impossible counters"),
        ('{"capacity": "8", "start": 0, "end": 5}', "impossible counters"),
        ('["capacity"]', "not a preference buffer's metadata"),
    ],
)
def test_a_damaged_meta_json_is_named(tmp_path, content, match):
    committed(tmp_path)
    (tmp_path / "meta.json").write_text(content)
    with pytest.raises(IntegrityError, match=rf"meta\.json .*{match}|{match}"):
        PreferenceBuffer(tmp_path)


def test_damaged_tensordict_metadata_or_checksums_are_named(tmp_path):
    committed(tmp_path)
    (tmp_path / "checksums").write_bytes(b"\0" * 7)
    with pytest.raises(IntegrityError, match="checksums has 7 bytes"):
        PreferenceBuffer(tmp_path)
    (tmp_path / "checksums").write_bytes(b"\0" * 4 * 16)  # right size, wrong sums: later
    meta = tmp_path / "data" / "meta.json"
    garbage = b"{" * meta.stat().st_size  # same size: the digest tells
    meta.write_bytes(garbage)
    with pytest.raises(IntegrityError, match=r"data/meta\.json differs from what was written"):
        PreferenceBuffer(tmp_path)
    meta.write_text("{}")
    with pytest.raises(IntegrityError, match=r"data/meta\.json has 2 bytes"):
        PreferenceBuffer(tmp_path)


def test_a_buffer_written_before_checksums_gets_them_once(tmp_path):
    PreferenceBuffer(tmp_path, capacity=8, spare=1).extend(make_pairs(0, 5))  # 0.1.0's layout
    (tmp_path / "checksums").unlink()
    with pytest.raises(IntegrityError, match="checksums is missing"):
        PreferenceBuffer(tmp_path)
    meta = json.loads((tmp_path / "meta.json").read_text())
    old = {k: meta[k] for k in ("capacity", "start", "end")}  # what 0.1.0 wrote
    (tmp_path / "meta.json").write_text(json.dumps(old))
    with pytest.warns(UserWarning, match="no checksums"):
        PreferenceBuffer(tmp_path)
    assert len(PreferenceBuffer(tmp_path)) == 5  # verified against the recorded sums


@pytest.mark.parametrize("verify", [True, False])
def test_a_0_1_0_buffer_with_a_truncated_file_is_named_before_it_is_mapped(tmp_path, verify):
    """Measured before: the pixels read as zeros, the file regrew on disk, and the legacy
    migration recorded checksums over the zeros."""
    PreferenceBuffer(tmp_path, capacity=8, spare=1).extend(make_pairs(0, 5))
    meta = json.loads((tmp_path / "meta.json").read_text())
    (tmp_path / "meta.json").write_text(
        json.dumps({k: meta[k] for k in ("capacity", "start", "end")})
    )
    (tmp_path / "checksums").unlink()
    pixels = tmp_path / "data" / "segments" / "pixels.memmap"
    size = pixels.stat().st_size
    os.truncate(pixels, size // 2)
    with pytest.raises(IntegrityError, match=rf"pixels\.memmap has {size // 2} bytes, {size}"):
        PreferenceBuffer(tmp_path, verify=verify)
    assert pixels.stat().st_size == size // 2  # not regrown
    assert not (tmp_path / "checksums").exists()  # no sums over zeros


@pytest.mark.parametrize("spare", [1, 2, 3, 8])
def test_appends_wrap_and_evict_with_any_number_of_spare_slots(tmp_path, spare):
    buffer = PreferenceBuffer(tmp_path, capacity=4, spare=spare)
    for start in range(0, 30, 3):  # appends of 3: larger than some spares, smaller than others
        buffer.extend(make_pairs(start, 3))
        pairs = PreferenceBuffer(tmp_path)[:]
        assert pairs["seq"].tolist() == list(range(max(0, start + 3 - 4), start + 3))
        assert_intact(pairs)
    assert json.loads((tmp_path / "meta.json").read_text())["slots"] == 4 + spare


def outside_files(outside: Path) -> dict[str, bytes]:
    return {str(p): p.read_bytes() for p in sorted(outside.rglob("*")) if p.is_file()}


@pytest.mark.parametrize(
    "name, how",
    [
        ("meta.json.tmp", "dangling"),
        ("lock", "dangling"),
        ("checksums", "relinked"),
        ("data", "relinked"),
        ("data/segments", "relinked"),
        ("data/label.memmap", "relinked"),
    ],
)
def test_a_link_planted_in_a_buffer_is_refused_by_name_and_never_written_through(
    tmp_path, name, how
):
    """Resumed with a link in it, the buffer refuses it before it writes. Measured before: a
    dangling ``lock`` or ``meta.json.tmp`` was created outside (and meta.json became the
    link), the labels and checksums of the next append were written into the moved files."""
    prefs, outside = tmp_path / "prefs", tmp_path / "outside"
    outside.mkdir()
    PreferenceBuffer(prefs, capacity=10).extend(make_pairs(0, 3))
    plant_link(prefs / name, how, outside)
    before = outside_files(outside)
    with pytest.raises(IntegrityError, match=re.escape(str(prefs / name))):
        PreferenceBuffer(prefs).extend(make_pairs(3, 2))
    assert outside_files(outside) == before and not (outside / "dangling").exists()


def test_a_temporary_file_planted_while_open_is_never_written_through(tmp_path):
    outside = tmp_path / "outside"
    outside.mkdir()
    buffer = PreferenceBuffer(tmp_path / "prefs", capacity=10)
    buffer.extend(make_pairs(0, 3))
    plant_link(tmp_path / "prefs" / "meta.json.tmp", "dangling", outside)
    with pytest.raises(IntegrityError, match=r"meta\.json\.tmp is a symbolic link"):
        buffer.extend(make_pairs(3, 2))
    assert not (outside / "dangling").exists()
    (tmp_path / "prefs" / "meta.json.tmp").unlink()
    assert len(PreferenceBuffer(tmp_path / "prefs")) == 3  # the refused append left nothing


def test_a_buffer_inside_a_run_refuses_a_link_at_its_directory(tmp_path):
    """``root=run_dir`` (the recipe's): a relinked ``preferences/`` is refused; the buffer's
    directory alone (no root) may be a link, as a run directory may."""
    run, outside = tmp_path / "run", tmp_path / "outside"
    outside.mkdir()
    PreferenceBuffer(run / "preferences", capacity=10, root=run).extend(make_pairs(0, 3))
    plant_link(run / "preferences", "relinked", outside)
    with pytest.raises(IntegrityError, match=re.escape(str(run / "preferences"))):
        PreferenceBuffer(run / "preferences", root=run)
    assert len(PreferenceBuffer(run / "preferences")) == 3
