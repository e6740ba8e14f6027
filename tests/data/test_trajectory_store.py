"""Tests of torchrl_pref.data.trajectory_store (TrajectoryStore)."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs import InitTracker, TransformedEnv

from tests._envs import MovingSquareEnv
from torchrl_pref import TrajectoryStore


def episodes(lengths, first_id=0, with_done=False):
    """Steps of consecutive episodes; every step records its episode and position."""
    ids, steps = [], []
    for i, n in enumerate(lengths):
        ids.append(torch.full((n,), first_id + i))
        steps.append(torch.arange(n))
    ids, steps = torch.cat(ids), torch.cat(steps)
    td = TensorDict(
        episode=ids,
        t=steps,
        pixels=torch.zeros(len(ids), 1, 4, 4, dtype=torch.uint8),
        batch_size=[len(ids)],
    )
    if with_done:
        last = torch.cat([torch.arange(n) == n - 1 for n in lengths])
        td["next", "done"] = last.unsqueeze(-1)
    else:
        td["is_init"] = (steps == 0).unsqueeze(-1)
    return td


def assert_consecutive(segments):
    assert (segments["episode"] == segments["episode"][:, :1]).all()
    assert (segments["t"].diff(dim=1) == 1).all()


@pytest.mark.parametrize("with_done", [False, True])
def test_segments_stay_inside_episodes(with_done):
    store = TrajectoryStore(capacity=1000)
    store.extend(episodes([30, 12, 50, 25], with_done=with_done))
    assert store.num_episodes == 4 and len(store) == 117
    segments = store.sample_segments(500, length=20, generator=torch.Generator().manual_seed(0))
    assert segments.batch_size == (500, 20)
    assert_consecutive(segments)
    assert not (segments["episode"][:, 0] == 1).any()  # 12 steps < 20: skipped


def test_last_step_is_reachable():
    """A uniform step + offset covers an episode's last step often; a uniform start rarely."""
    store = TrajectoryStore(capacity=10_000)
    store.extend(episodes([200] * 10))
    segments = store.sample_segments(2000, length=25, generator=torch.Generator().manual_seed(0))
    share_with_last = (segments["t"][:, -1] == 199).float().mean().item()
    # P[segment ends at step 199] = P[step - offset >= 175] = 325 / 5000 = 0.065;
    # a uniform start in [0, 175] would give 1 / 176 = 0.006
    assert 0.05 < share_with_last < 0.08
    coverage = torch.zeros(200)
    coverage.index_add_(0, segments["t"].flatten(), torch.ones(segments["t"].numel()))
    assert (coverage > 0).all()


def test_wraparound_never_mixes_old_and_new():
    store = TrajectoryStore(capacity=100)
    store.extend(episodes([40, 40]))
    store.extend(episodes([30, 40], first_id=2))  # overwrites the first 50 steps
    assert len(store) == 100
    segments = store.sample_segments(1000, length=15, generator=torch.Generator().manual_seed(1))
    assert_consecutive(segments)
    # episode 0 is gone; only steps 10..39 of episode 1 remain
    assert not (segments["episode"] == 0).any()
    first_steps = segments["t"][segments["episode"] == 1]
    assert first_steps.min() == 10
    assert store.num_episodes == 3


def test_streams_continue_across_calls():
    store = TrajectoryStore(capacity=1000)
    env = TransformedEnv(MovingSquareEnv(max_steps=15), InitTracker())
    env.set_seed(0)
    rollout = env.rollout(40, break_when_any_done=False)  # episodes of 15, 15, 10 steps
    two_streams = torch.stack([rollout, rollout.clone()])  # [B=2, T]
    store.extend(two_streams[:, :20])
    store.extend(two_streams[:, 20:])
    assert store.num_episodes == 6
    segments = store.sample_segments(300, length=15, generator=torch.Generator().manual_seed(0))
    # each segment is one whole 15-step episode: step counts 1..15 in order
    counts = segments["next", "step_count"].squeeze(-1)
    assert torch.equal(counts, torch.arange(1, 16).expand_as(counts))


def test_memmap_storage(tmp_path):
    store = TrajectoryStore(capacity=200, storage="memmap", scratch_dir=str(tmp_path))
    store.extend(episodes([60, 60]))
    segments = store.sample_segments(10, length=30)
    assert_consecutive(segments)
    assert any(tmp_path.iterdir())


def test_errors():
    with pytest.raises(ValueError, match="capacity"):
        TrajectoryStore(capacity=0)
    with pytest.raises(ValueError, match="storage"):
        TrajectoryStore(capacity=10, storage="disk")
    store = TrajectoryStore(capacity=100)
    store.extend(episodes([5, 8]))
    with pytest.raises(ValueError, match=r"length 10 \(longest stored: 8 steps\)"):
        store.sample_segments(2, length=10)
    with pytest.raises(ValueError, match=r"\[T\] or \[B, T\]"):
        store.extend(episodes([4]).expand(2, 2, 4))


def test_dumps_loads_roundtrip(tmp_path):
    store = TrajectoryStore(capacity=100)
    store.extend(episodes([40, 40]))
    store.extend(episodes([30, 40], first_id=2))
    store.dumps(tmp_path / "store")
    restored = TrajectoryStore(capacity=100)
    restored.loads(tmp_path / "store")
    assert len(restored) == 100 and restored.num_episodes == store.num_episodes
    gen = torch.Generator().manual_seed(3)
    a = store.sample_segments(50, length=15, generator=gen)
    gen.manual_seed(3)
    b = restored.sample_segments(50, length=15, generator=gen)
    assert torch.equal(a["t"], b["t"]) and torch.equal(a["episode"], b["episode"])
    restored.extend(episodes([20], first_id=4))  # keeps going where it stopped...
    store.extend(episodes([20], first_id=4))
    assert restored.num_episodes == store.num_episodes == 4  # ...exactly as the original
    gen.manual_seed(4)
    a = store.sample_segments(50, length=15, generator=gen)
    gen.manual_seed(4)
    assert torch.equal(restored.sample_segments(50, length=15, generator=gen)["t"], a["t"])
    with pytest.raises(ValueError, match="capacity 100, not 50"):
        TrajectoryStore(capacity=50).loads(tmp_path / "store")


def test_held_out_episodes_never_give_query_segments():
    store = TrajectoryStore(capacity=10_000, holdout_every=5, holdout_offset=2)
    store.extend(episodes([40] * 20))
    held = {e for e in range(20) if store.is_heldout(e)}
    assert held == {3, 8, 13, 18}  # (e + 2) % 5 == 0: one episode in five
    gen = torch.Generator().manual_seed(0)
    train = store.sample_pairs(500, 10, gen)["segments", "episode"].unique().tolist()
    heldout = store.sample_pairs(200, 10, gen, split="heldout")["segments", "episode"]
    assert set(train) == set(range(20)) - held  # queries: every other episode, none held out
    assert set(heldout.unique().tolist()) == held
    both = store.sample_segments(2000, 10, gen, split="all")["episode"].unique().tolist()
    assert set(both) == set(range(20))
    with pytest.raises(ValueError, match="split"):
        store.sample_segments(1, 10, split="test")
    with pytest.raises(ValueError, match="held-out episode holds a segment of length 50"):
        store.sample_segments(1, 50, split="heldout")
    with pytest.raises(ValueError, match="holdout_every"):
        TrajectoryStore(capacity=10, holdout_every=1)
    plain = TrajectoryStore(capacity=1000)
    plain.extend(episodes([20] * 3))
    assert not any(plain.is_heldout(e) for e in range(3))
