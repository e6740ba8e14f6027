"""Tests of torchrl_pref.modules.dedupe and of a RewardEnsemble scoring distinct inputs once."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict

from torchrl_pref import MotionMaskAugment, PreferenceLoss, RewardEnsemble
from torchrl_pref.modules import dedupe
from torchrl_pref.modules.dedupe import unique_rows


def frames_with_repeats(n=60, distinct=20, shape=(1, 36, 36), seed=0):
    gen = torch.Generator().manual_seed(seed)
    pool = torch.randint(0, 256, (distinct, *shape), generator=gen, dtype=torch.uint8)
    return pool[torch.randint(distinct, (n,), generator=gen)]


def assert_exact_grouping(rows, first, inverse):
    flat = rows.reshape(rows.shape[0], -1)
    assert torch.equal(flat, flat[first[inverse]])
    assert torch.equal(first, first.sort().values)  # in order of first appearance


@pytest.mark.parametrize("shape", [(1, 36, 36), (3, 5, 7)])  # 7*5*3 bytes: not a word multiple
def test_groups_equal_rows_exactly(shape):
    rows = frames_with_repeats(shape=shape)
    first, inverse = unique_rows(rows)
    assert first.numel() == torch.unique(rows.reshape(60, -1), dim=0).shape[0]
    assert_exact_grouping(rows, first, inverse)


def test_all_distinct_gives_none():
    rows = torch.arange(8 * 4, dtype=torch.uint8).view(8, 4)
    assert unique_rows(rows) is None


def test_the_action_is_part_of_the_input():
    frames = torch.zeros(4, 1, 2, 2, dtype=torch.uint8)
    action = torch.tensor([[0.0], [1.0], [0.0], [1.0]])
    first, inverse = unique_rows(frames, action)
    assert first.tolist() == [0, 1] and inverse.tolist() == [0, 1, 0, 1]


def test_float_rows_compare_bits():
    rows = torch.tensor([[0.5, 1.0], [0.5, 1.0], [0.5, 1.0 + 1e-7]])
    assert unique_rows(rows)[1].tolist() == [0, 0, 1]


def test_a_hash_collision_never_merges_different_rows(monkeypatch):
    def every_row_collides(data, part=0):
        return torch.zeros(data.shape[0], dtype=torch.long)

    monkeypatch.setattr(dedupe, "_hashes", every_row_collides)
    rows = frames_with_repeats()
    result = unique_rows(rows)
    assert result is not None
    assert_exact_grouping(rows, *result)


def test_rewards_and_gradients_are_those_of_the_full_batch():
    frames = frames_with_repeats(n=4 * 2 * 6, distinct=12).view(4, 2, 6, 1, 36, 36)
    pairs = TensorDict(
        segments=TensorDict(pixels=frames, batch_size=[4, 2, 6]),
        label=torch.tensor([0.0, 1.0, 0.5, 1.0]),
        batch_size=[4],
    )
    results = []
    for flag in (False, True):
        torch.manual_seed(0)
        ensemble = RewardEnsemble((1, 36, 36), num_members=2, precision="float32", dedupe=flag)
        out = PreferenceLoss(ensemble, augment=MotionMaskAugment(sigmas=(1.0,)))(pairs)
        (out["loss_ce"] + out["loss_inv"]).backward()
        grads = [p.grad.clone() for p in ensemble.parameters()]
        results.append((ensemble(frames), out["loss_ce"], out["loss_inv"], grads))
    (r0, ce0, inv0, g0), (r1, ce1, inv1, g1) = results
    torch.testing.assert_close(r1, r0)
    torch.testing.assert_close(ce1, ce0)
    torch.testing.assert_close(inv1, inv0)
    for a, b in zip(g0, g1, strict=True):
        torch.testing.assert_close(b, a, rtol=1e-4, atol=1e-6)


def test_dedupe_scores_fewer_frames():
    ensemble = RewardEnsemble((1, 36, 36), num_members=1, precision="float32")
    seen = []
    ensemble.members[0].register_forward_hook(lambda m, args, out: seen.append(args[0].shape[0]))
    ensemble(frames_with_repeats(n=60, distinct=20))
    assert seen == [20]


def test_a_hash_collision_never_merges_rows_that_differ_in_one_part_only(monkeypatch):
    monkeypatch.setattr(dedupe, "_hashes", lambda data, part=0: torch.zeros(data.shape[0]).long())
    frames = torch.zeros(4, 3, 8, 8, dtype=torch.uint8)  # 192 bytes: the 64-bit words' view
    action = torch.tensor([[0.0], [1.0], [0.0], [1.0]])
    first, inverse = unique_rows(frames, action)
    # rows 1 and 3 differ from row 0 in the action: each kept apart; row 2 is row 0
    assert inverse[2] == inverse[0] and len({inverse[0], inverse[1], inverse[3]}) == 3
    assert_exact_grouping(torch.cat([frames.flatten(1).float(), action], 1), first, inverse)


def test_odd_sized_rows_and_64_bit_rows_group_alike():
    odd = torch.tensor([[1, 2, 3], [1, 2, 3], [1, 2, 4]], dtype=torch.uint8)  # padded words
    wide = odd.repeat(1, 8)  # 24 bytes: a whole number of 64-bit words
    assert unique_rows(odd)[1].tolist() == unique_rows(wide)[1].tolist() == [0, 0, 1]
