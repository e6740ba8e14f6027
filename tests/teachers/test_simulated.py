"""Tests of torchrl_pref.teachers."""

from __future__ import annotations

import math

import pytest
import torch
from tensordict import TensorDict

from torchrl_pref import SimulatedTeacher
from torchrl_pref.teachers import PRESETS


def pairs_from_rewards(rewards: torch.Tensor) -> TensorDict:
    return TensorDict({("segments", "true_reward"): rewards}, batch_size=rewards.shape[:1])


def random_pairs(n=10_000, steps=5, seed=0):
    gen = torch.Generator().manual_seed(seed)
    return pairs_from_rewards(torch.rand(n, 2, steps, generator=gen))


def test_oracle_prefers_higher_return():
    rewards = random_pairs()["segments", "true_reward"]
    labels, mask = SimulatedTeacher().label(random_pairs())
    returns = rewards.sum(-1)
    assert mask.all()
    assert torch.equal(labels, (returns[:, 1] > returns[:, 0]).float())


def test_ties_go_to_segment_zero_when_deterministic():
    labels, _ = SimulatedTeacher(beta=-1).label(pairs_from_rewards(torch.ones(3, 2, 4)))
    assert labels.tolist() == [0.0, 0.0, 0.0]


def test_trailing_unit_dim_accepted():
    labels, _ = SimulatedTeacher().label(pairs_from_rewards(torch.tensor([[[0.0], [1.0]]])))
    assert labels.tolist() == [1.0]


def test_mistake_rate():
    teacher = SimulatedTeacher.from_preset("mistake", seed=0)
    pairs = random_pairs()
    returns = pairs["segments", "true_reward"].sum(-1)
    labels, _ = teacher.label(pairs)
    flipped = (labels != (returns[:, 1] > returns[:, 0]).float()).float().mean().item()
    assert 0.09 < flipped < 0.11


def test_noisy_teacher_follows_bradley_terry():
    # gap of ln(3): P[1 preferred] = sigmoid(ln 3) = 0.75 with beta = 1
    rewards = torch.zeros(20_000, 2, 1)
    rewards[:, 1] = math.log(3)
    labels, _ = SimulatedTeacher.from_preset("noisy", seed=0).label(pairs_from_rewards(rewards))
    assert abs(labels.mean().item() - 0.75) < 0.01


def test_myopic_weighs_recent_steps():
    # segment 0 earns early, segment 1 earns less but late
    rewards = torch.tensor([[[1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 0.8]]])
    pairs = pairs_from_rewards(rewards)
    assert SimulatedTeacher().label(pairs)[0].item() == 0.0
    assert SimulatedTeacher.from_preset("myopic").label(pairs)[0].item() == 1.0  # 0.9**3 < 0.8


def test_skip_counts_and_threshold():
    teacher = SimulatedTeacher.from_preset("skip")
    teacher.update_thresholds(mean_episode_return=100.0, segment_length=10, episode_length=100)
    assert teacher.thresholds.skip == pytest.approx(1.0)  # margin 10 x eps 0.1
    rewards = torch.zeros(4, 2, 10)
    rewards[0, 1] = 0.5  # best return 5 > 1: asked
    rewards[1, 0] = 0.05  # best return 0.5 < 1: skipped
    _, mask = teacher.label(pairs_from_rewards(rewards))
    assert mask.tolist() == [True, False, False, False]
    assert teacher.counts.as_dict() == {"asked": 4, "labelled": 1, "equal": 0, "skipped": 3}


def test_equal_label_and_thresholds_do_not_compound():
    teacher = SimulatedTeacher.from_preset("equal")
    for _ in range(3):  # B-Pref multiplied by eps again on every update
        teacher.update_thresholds(mean_episode_return=50.0, segment_length=10, episode_length=50)
    assert teacher.thresholds.equal == pytest.approx(1.0)  # margin 10 x eps 0.1, once
    rewards = torch.zeros(2, 2, 10)
    rewards[0, 1] = 0.05  # gap 0.5 < 1: equal
    rewards[1, 1] = 0.5  # gap 5: decided
    labels, mask = teacher.label(pairs_from_rewards(rewards))
    assert labels.tolist() == [0.5, 1.0] and mask.all()
    assert teacher.counts.equal == 1


def test_equal_threshold_is_a_magnitude_for_negative_returns():
    teacher = SimulatedTeacher.from_preset("equal")
    teacher.update_thresholds(mean_episode_return=-50.0, segment_length=10, episode_length=50)
    assert teacher.thresholds.equal == pytest.approx(1.0)
    rewards = torch.full((2, 2, 10), -0.1)
    rewards[0, 1] = -0.15  # gap 0.5 < 1: equal
    rewards[1, 1, -1] = 100.0  # the flag: decided
    labels, mask = teacher.label(pairs_from_rewards(rewards))
    assert labels.tolist() == [0.5, 1.0] and mask.all()


def test_fixed_equal_threshold_ignores_the_return_scale():
    teacher = SimulatedTeacher(equal_threshold=2.0)
    teacher.update_thresholds(mean_episode_return=1000.0, segment_length=10, episode_length=50)
    assert teacher.thresholds.equal == 2.0
    rewards = torch.zeros(2, 2, 10)
    rewards[0, 1] = 0.15  # gap 1.5 < 2: equal
    rewards[1, 1] = 0.25  # gap 2.5: decided
    labels, _ = teacher.label(pairs_from_rewards(rewards))
    assert labels.tolist() == [0.5, 1.0]
    with pytest.raises(ValueError, match="equal_threshold"):
        SimulatedTeacher(equal_threshold=-1.0)


def test_seeded_teachers_are_reproducible():
    a = SimulatedTeacher(beta=1.0, eps_mistake=0.2, seed=3).label(random_pairs(1000))[0]
    b = SimulatedTeacher(beta=1.0, eps_mistake=0.2, seed=3).label(random_pairs(1000))[0]
    assert torch.equal(a, b)


@pytest.mark.parametrize("name", list(PRESETS))
def test_presets(name):
    teacher = SimulatedTeacher.from_preset(name)
    labels, mask = teacher.label(random_pairs(100))
    assert labels.shape == mask.shape == (100,)
    assert ((labels == 0) | (labels == 0.5) | (labels == 1)).all()


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"gamma": 0.0}, "gamma"),
        ({"eps_mistake": 1.5}, "eps_mistake"),
        ({"eps_skip": -0.1}, "eps_skip"),
    ],
)
def test_bad_options(kwargs, match):
    with pytest.raises(ValueError, match=match):
        SimulatedTeacher(**kwargs)


def test_bad_input():
    with pytest.raises(ValueError, match="Unknown teacher preset"):
        SimulatedTeacher.from_preset("lazy")
    with pytest.raises(KeyError, match="true_reward"):
        SimulatedTeacher().label(TensorDict(batch_size=[2]))
    with pytest.raises(ValueError, match=r"\[B, 2, T\]"):
        SimulatedTeacher().label(pairs_from_rewards(torch.zeros(2, 3, 4)))


def test_state_dict_roundtrip():
    teacher = SimulatedTeacher(beta=1.0, eps_equal=0.1, seed=0)
    teacher.update_thresholds(10.0, 5, 10)
    teacher.label(random_pairs(50))
    copy = SimulatedTeacher(beta=1.0, eps_equal=0.1)
    copy.load_state_dict(teacher.state_dict())
    assert copy.counts == teacher.counts and copy.thresholds == teacher.thresholds
    assert torch.equal(copy.label(random_pairs(50))[0], teacher.label(random_pairs(50))[0])


def test_the_goal_preset_decides_only_by_reaching_the_flag():
    """MountainCar, 50-step segments: fuel (0.1 a^2 a step) never decides, the flag does."""
    gen = torch.Generator().manual_seed(0)
    actions = torch.rand(400, 2, 50, generator=gen) * 2 - 1
    fuel = -0.1 * actions**2  # the worst segment costs 5.0
    reached = torch.zeros(400, 2, 50)
    reached[:100, 1, -1] = 100.0  # segment 1 reaches the flag in the first 100 pairs
    reached[100:200, 0, 10] = 100.0  # segment 0 in the next 100
    teacher = SimulatedTeacher.from_preset("goal", seed=0)
    labels, mask = teacher.label(pairs_from_rewards(fuel + reached))
    assert mask.all()
    assert (labels[:100] == 1).all() and (labels[100:200] == 0).all()
    assert (labels[200:] == 0.5).all()  # fuel alone: equal
    oracle, _ = SimulatedTeacher.from_preset("oracle").label(pairs_from_rewards(fuel + reached))
    assert (oracle[200:] != 0.5).all()  # B-Pref's oracle decides on fuel
    assert SimulatedTeacher.from_preset("goal", equal_threshold=None).equal_threshold == 5.0
    assert SimulatedTeacher.from_preset("goal", equal_threshold=1.0).equal_threshold == 1.0
