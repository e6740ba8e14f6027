"""The rankers that read no pixel (torchrl_pref.studies.baselines)."""

from __future__ import annotations

import math

import torch
from tensordict import TensorDict

from torchrl_pref.studies.baselines import action_cost_returns, action_cost_scores


def pairs_of(actions: torch.Tensor, true_reward: torch.Tensor, goal=None) -> TensorDict:
    segments = {"action": actions, "true_reward": true_reward}
    if goal is not None:
        segments["goal"] = goal
    return TensorDict(
        segments=TensorDict(segments, batch_size=actions.shape[:3]),
        batch_size=actions.shape[:1],
    )


def test_the_ranker_s_return_is_minus_the_squared_actions_summed():
    actions = torch.tensor([[[[1.0, 2.0]], [[0.5, 0.0]]]])  # 1 pair, 2 segments, T=1, 2 dims
    returns = action_cost_returns(pairs_of(actions, torch.zeros(1, 2, 1)))
    assert returns.tolist() == [[-5.0, -0.25]]


def test_it_orders_fuel_costs_right_and_a_goal_wrong():
    """MountainCar's reward without the flag is the fuel: the ranker gets every such pair;
    with the flag in the pushing segment (+100), it ranks that pair wrong."""
    torch.manual_seed(0)
    actions = torch.rand(40, 2, 5, 1) * 2 - 1
    fuel = -0.1 * (actions**2).squeeze(-1)
    scores = action_cost_scores(pairs_of(actions, fuel))
    assert scores["accuracy"] == 1.0 and scores["decided_pairs"] == 40
    assert "goal_accuracy" not in scores
    goal = torch.zeros(40, 2, 5, dtype=torch.bool)
    pushing = (actions**2).sum((2, 3)).argmax(1)  # the segment that burns more fuel
    reward = fuel.clone()
    reward[torch.arange(40), pushing, -1] += 100.0
    goal[torch.arange(40), pushing, -1] = True
    scores = action_cost_scores(pairs_of(actions, reward, goal))
    assert scores["accuracy"] == 0.0 and scores["goal_accuracy"] == 0.0
    assert math.isfinite(scores["pearson_segment"])
