"""Rankers that read no pixel: what a reward model's held-out scores must beat.

A reward learned from frames that scores no better on held-out pairs than a ranker blind
to the frames has not shown that it learned anything from them. MountainCar's true reward
is mostly the fuel an action burns (``-0.1 a^2`` a step), so ranking segments by the
fuel they burn alone orders most pairs right: a reward model whose input has the action
(``use_action: true``) can score high without looking at the car.
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey

from torchrl_pref.feedback.scores import pair_scores, true_returns


def action_cost_returns(
    pairs: TensorDictBase, segments_key: NestedKey = "segments", action_key: NestedKey = "action"
) -> torch.Tensor:
    """Each segment's return under the ranker that reads the actions only: ``-sum a^2``
    over its steps and action dimensions, ``[N, 2]``."""
    action = pairs.get(segments_key).get(action_key).double()
    return -(action**2).flatten(2).sum(-1)


def action_cost_scores(
    pairs: TensorDictBase,
    segments_key: NestedKey = "segments",
    true_reward_key: NestedKey = "true_reward",
    goal_key: NestedKey | None = "goal",
) -> dict[str, float]:
    """:func:`~torchrl_pref.feedback.scores.pair_scores` of :func:`action_cost_returns`
    against the pairs' true returns (and goals, where the segments hold them).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> segments = TensorDict(
        ...     action=torch.tensor([[[[0.0], [0.0]], [[1.0], [1.0]]]]),  # [1 pair, 2, T=2, 1]
        ...     true_reward=torch.tensor([[[0.0, 0.0], [-0.1, -0.1]]]), batch_size=[1, 2, 2])
        >>> action_cost_scores(TensorDict(segments=segments, batch_size=[1]))["accuracy"]
        1.0
    """
    true, goal = true_returns(pairs, segments_key, true_reward_key, goal_key)
    return pair_scores(action_cost_returns(pairs, segments_key), true, goal)
