"""Tests of torchrl_pref.feedback.scores: one definition of each reward score."""

from __future__ import annotations

import math

import torch
from tensordict import TensorDict

from torchrl_pref import RewardEnsemble, ensemble_rewards, pair_scores, reward_scores, step_scores


def test_accuracy_counts_only_pairs_the_true_return_decides():
    learned = torch.tensor([[0.0, 1.0], [2.0, 1.0], [0.0, 3.0], [1.0, 0.0]])
    true = torch.tensor([[0.0, 5.0], [1.0, 2.0], [4.0, 4.0], [3.0, 1.0]])
    scores = pair_scores(learned, true)
    assert scores["decided_pairs"] == 3
    assert math.isclose(scores["accuracy"], 2 / 3)


def test_goal_accuracy_ranks_the_goal_segment_first():
    learned = torch.tensor([[0.0, 1.0], [2.0, 1.0], [5.0, 0.0]])
    true = torch.tensor([[0.0, 100.0], [0.0, 100.0], [0.0, 1.0]])
    goal = torch.tensor([[False, True], [False, True], [False, False]])
    scores = pair_scores(learned, true, goal)
    assert scores["goal_pairs"] == 2 and scores["goal_accuracy"] == 0.5
    assert math.isnan(
        pair_scores(learned, true, torch.zeros(3, 2, dtype=torch.bool))["goal_accuracy"]
    )


def test_correlations():
    x = torch.arange(10.0)
    assert math.isclose(step_scores(x, 2 * x + 1)["pearson_step"], 1.0, rel_tol=1e-9)
    assert math.isclose(step_scores(x, x**3)["spearman_step"], 1.0, rel_tol=1e-9)
    assert math.isnan(step_scores(x, torch.ones(10))["pearson_step"])


def test_reward_scores_read_the_ensemble_mean_over_segments():
    torch.manual_seed(0)
    ensemble = RewardEnsemble((1, 16, 16), num_members=2, encoder="drq", feature_dim=8)
    pixels = torch.randint(0, 255, (6, 2, 4, 1, 16, 16), dtype=torch.uint8)
    segments = TensorDict(pixels=pixels, true_reward=torch.randn(6, 2, 4), batch_size=[6, 2, 4])
    pairs = TensorDict(segments=segments, batch_size=[6])
    learned = ensemble_rewards(ensemble, segments).sum(-1)
    expected = pair_scores(learned, segments["true_reward"].sum(-1))
    assert reward_scores(ensemble, pairs, goal_key=None) == expected
