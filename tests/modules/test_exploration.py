"""Tests of torchrl_pref.exploration (state-entropy reward, seed-step policies)."""

from __future__ import annotations

import pytest
import torch

from torchrl_pref.transforms.state_entropy import StateEntropyReward


def brute_force_kth(states, reference, k):
    dist = torch.cdist(states, reference)
    return dist.sort(dim=1).values[:, k]  # index 0 is the state itself (distance 0)


@pytest.mark.parametrize("chunk", [7, 10_000])
def test_matches_brute_force_across_chunks(chunk):
    gen = torch.Generator().manual_seed(0)
    reference = torch.randn(300, 4, generator=gen)
    states = reference[:50]
    reward = StateEntropyReward(k=5, chunk=chunk)
    assert torch.allclose(
        reward.distances(states, reference), brute_force_kth(states, reference, 5)
    )


def test_isolated_states_earn_more():
    cluster = torch.randn(100, 2) * 0.01
    outlier = torch.tensor([[5.0, 5.0]])
    reference = torch.cat([cluster, outlier])
    r = StateEntropyReward(k=3)(reference, reference, normalise=False)
    assert r[-1] > 10 * r[:-1].max()


def test_normalisation_by_running_std():
    gen = torch.Generator().manual_seed(0)
    reference = torch.randn(200, 3, generator=gen)
    reward = StateEntropyReward(k=5, momentum=1.0)
    raw = reward.distances(reference, reference)
    out = reward(reference, reference)
    assert torch.allclose(out, raw / raw.std(unbiased=False))
    assert abs(out.std(unbiased=False).item() - 1.0) < 1e-5


def test_equal_distances_stay_finite():
    reference = torch.arange(10.0).unsqueeze(-1) * 2  # nearest neighbour always 2 away
    out = StateEntropyReward(k=1)(reference, reference)
    assert torch.allclose(out, torch.full((10,), 100.0))  # 2 / (1% of the mean 2)


def test_bad_k():
    with pytest.raises(ValueError, match="k must be"):
        StateEntropyReward(k=0)


def test_standardise_gives_each_dimension_equal_weight():
    # dimension 1 is 100x smaller: raw distances ignore it, standardised ones do not
    reference = torch.stack([torch.linspace(0, 1, 11), torch.linspace(0, 0.01, 11)], -1)
    far_in_small_dim = torch.tensor([[0.5, 0.01], [0.5, 0.005]])
    raw = StateEntropyReward(k=1).distances(far_in_small_dim, reference)
    scaled = StateEntropyReward(k=1, standardise=True).distances(far_in_small_dim, reference)
    assert raw[0] < raw[1] * 1.01  # raw: the small dimension barely moves the distance
    assert scaled[0] > scaled[1] * 1.5  # standardised, the off-diagonal point is more novel
    expected = StateEntropyReward(k=1).distances(
        far_in_small_dim / reference.std(0), reference / reference.std(0)
    )
    torch.testing.assert_close(scaled, expected)


def make_seeded(seed_steps: int, repeat: int = 1):
    from tensordict.nn import TensorDictModule
    from torchrl.data import Bounded

    from torchrl_pref.modules.exploration import HeldRandomPolicy, SeedStepsThenPolicy

    torch.manual_seed(0)
    net = TensorDictModule(torch.nn.Linear(3, 2), ["observation"], ["action"])
    seed = HeldRandomPolicy(
        Bounded(-1.0, 1.0, (2,)), repeat=repeat, generator=torch.Generator().manual_seed(1)
    )
    return SeedStepsThenPolicy(seed, net, seed_steps), net


def step(batch: int = 4, start: bool = False):
    from tensordict import TensorDict

    return TensorDict(
        observation=torch.ones(batch, 3),
        is_init=torch.full((batch, 1), start),
        batch_size=[batch],
    )


def test_seed_steps_come_first_then_the_policy_with_the_same_keys():
    from torchrl.data import Bounded

    from torchrl_pref.modules.exploration import HeldRandomPolicy

    seeded, net = make_seeded(seed_steps=3, repeat=2)
    reference = HeldRandomPolicy(
        Bounded(-1.0, 1.0, (2,)), repeat=2, generator=torch.Generator().manual_seed(1)
    )
    outs = [seeded(step(start=i == 0)) for i in range(5)]
    for i in range(3):  # the seed policy's draws, held as it holds them
        assert torch.equal(outs[i]["action"], reference(step(start=i == 0))["action"])
        assert not torch.equal(outs[i]["action"], net(step())["action"])
    for out in outs[3:]:
        assert torch.equal(out["action"], net(step())["action"])
    assert len({tuple(sorted(o.keys())) for o in outs}) == 1  # a rollout stacks them
    assert seeded.steps == 5


def test_a_stochastic_policy_draws_nothing_during_the_seed_steps():
    """The seed steps take the same actions, and leave torch's generator where the
    seed policy alone leaves it, whatever policy follows them."""
    from tensordict.nn import NormalParamExtractor, TensorDictModule
    from torchrl.data import Bounded
    from torchrl.envs import ExplorationType, set_exploration_type
    from torchrl.modules import ProbabilisticActor, TanhNormal

    from torchrl_pref.modules.exploration import HeldRandomPolicy, SeedStepsThenPolicy

    def seeded_by(net_seed: int, seed_steps: int = 3):
        torch.manual_seed(net_seed)
        net = torch.nn.Sequential(torch.nn.Linear(3, 4), NormalParamExtractor())
        actor = ProbabilisticActor(
            TensorDictModule(net, ["observation"], ["loc", "scale"]),
            in_keys=["loc", "scale"],
            distribution_class=TanhNormal,
        )
        return SeedStepsThenPolicy(HeldRandomPolicy(Bounded(-1.0, 1.0, (2,))), actor, seed_steps)

    runs = []
    for net_seed in (0, 1):
        seeded = seeded_by(net_seed)
        torch.manual_seed(7)
        with set_exploration_type(ExplorationType.RANDOM):  # as a collector runs it
            actions = [seeded(step(start=i == 0))["action"] for i in range(3)]
        runs.append((torch.stack(actions), torch.rand(1)))
    torch.manual_seed(7)
    alone = HeldRandomPolicy(Bounded(-1.0, 1.0, (2,)))
    expected = torch.stack([alone(step(start=i == 0))["action"] for i in range(3)])
    expected_next = torch.rand(1)
    for actions, next_draw in runs:
        assert torch.equal(actions, expected)
        assert torch.equal(next_draw, expected_next)


def test_weight_updates_reach_the_policy_and_leave_the_step_count_alone():
    """What a remote collector's copy receives: the learner's parameters and buffers."""
    import copy

    from tensordict import TensorDict

    learner, _ = make_seeded(seed_steps=2)
    worker = copy.deepcopy(learner)
    for _ in range(3):
        worker(step())
    with torch.no_grad():
        learner.policy.module.bias.fill_(5.0)
    TensorDict.from_module(learner).data.to_module(worker)
    assert worker.steps == 3 and learner.steps == 0
    out = worker(step())["action"]
    assert torch.equal(out, learner.policy(step())["action"])


def test_negative_seed_steps_are_refused():
    with pytest.raises(ValueError, match="seed_steps must be >= 0"):
        make_seeded(seed_steps=-1)
