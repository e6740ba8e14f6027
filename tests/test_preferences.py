"""Tests of torchrl_pref.data.preferences (PreferenceBuffer)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest
import torch
from tensordict import MemoryMappedTensor, TensorDict

from torchrl_pref import PreferenceBuffer

REPO = Path(__file__).resolve().parents[1]


def make_pairs(first_seq: int, n: int, steps: int = 3, size: int = 8) -> TensorDict:
    """Pairs whose every entry is a function of their sequence number (checkable after reload)."""
    seq = torch.arange(first_seq, first_seq + n)
    pixels = (seq.view(n, 1, 1, 1, 1, 1) % 251).expand(n, 2, steps, 3, size, size).to(torch.uint8)
    return TensorDict(
        segments=TensorDict(pixels=pixels.clone(), batch_size=[n, 2, steps]),
        label=(seq % 3).float() / 2,  # 0, 0.5, 1
        seq=seq,
        batch_size=[n],
    )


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
    with pytest.raises(ValueError, match="pass capacity"):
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


WRITER = textwrap.dedent(
    """
    import sys, torch
    sys.path.insert(0, {repo!r})
    from tests.test_preferences import make_pairs
    from torchrl_pref import PreferenceBuffer
    buffer = PreferenceBuffer({path!r}, capacity=40)
    seq = len(buffer) and int(buffer[-1:]["seq"][0]) + 1
    print("ready", flush=True)
    while True:
        buffer.extend(make_pairs(seq, 3))
        seq += 3
    """
)


@pytest.mark.parametrize("delay", [0.05, 0.2, 0.5])
def test_sigkill_never_loses_or_corrupts_a_committed_label(tmp_path, delay):
    path = str(tmp_path / "prefs")
    committed_before = 0
    for _ in range(3):  # kill the writer three times, each time mid-stream
        proc = subprocess.Popen(
            [sys.executable, "-c", WRITER.format(repo=str(REPO), path=path)],
            stdout=subprocess.PIPE,
            env={**os.environ, "PYTHONPATH": str(REPO)},
        )
        assert proc.stdout.readline().strip() == b"ready"
        time.sleep(delay)
        proc.send_signal(signal.SIGKILL)
        proc.wait()
        buffer = PreferenceBuffer(path)
        pairs = buffer[:]
        seq = pairs["seq"]
        assert len(buffer) <= 40
        assert torch.equal(seq, torch.arange(int(seq[0]), int(seq[0]) + len(seq)))  # no gap
        assert_intact(pairs)
        assert int(seq[-1]) + 1 >= committed_before  # nothing committed was lost
        committed_before = int(seq[-1]) + 1
    assert committed_before > 3
