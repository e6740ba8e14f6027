"""Scores of a learned reward against the true one: one definition of each, used everywhere.

The recipe logs them as ``reward/heldout_<name>``, the reward-recovery study writes
them as ``heldout_<name>`` columns; both call :func:`reward_scores`.

* ``accuracy``: over the pairs whose true returns differ by more than ``tie_tol``
  (the true return decides the pair), the fraction whose learned returns are
  ordered the same way; ``decided_pairs`` counts those pairs.
* ``goal_accuracy``: over the pairs where exactly one segment reaches the goal
  (MountainCar's flag, sweep-into's success), the fraction whose learned return
  ranks that segment first; ``goal_pairs`` counts them. Absent (NaN) without such
  pairs (quadruped-walk has no goal).
* ``pearson_segment`` / ``spearman_segment``: correlation of learned and true
  segment returns, over both segments of every pair.
* ``pearson_step`` / ``spearman_step`` (:func:`step_scores`): the same per step.
"""

from __future__ import annotations

import math

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey

from torchrl_pref.modules.inference import ensemble_rewards
from torchrl_pref.modules.reward import RewardEnsemble


def pearson(x: torch.Tensor, y: torch.Tensor) -> float:
    """Pearson correlation of two flat tensors (NaN when either is constant)."""
    x, y = x.double().flatten(), y.double().flatten()
    x, y = x - x.mean(), y - y.mean()
    denom = (x.norm() * y.norm()).item()
    return float((x * y).sum() / denom) if denom > 0 else math.nan


def spearman(x: torch.Tensor, y: torch.Tensor) -> float:
    """Spearman rank correlation (ties broken by order)."""

    def rank(v: torch.Tensor) -> torch.Tensor:
        return v.flatten().argsort().argsort().double()

    return pearson(rank(x), rank(y))


def pair_scores(
    learned_returns: torch.Tensor,
    true_returns: torch.Tensor,
    goal: torch.Tensor | None = None,
    tie_tol: float = 1e-6,
) -> dict[str, float]:
    """Scores of learned segment returns ``[N, 2]`` against the true ones ``[N, 2]``.

    Args:
        learned_returns: learned returns of both segments of each pair.
        true_returns: true returns, same shape.
        goal: ``[N, 2]`` whether each segment reaches the goal, or None.
        tie_tol: true returns closer than this leave a pair undecided.

    Examples:
        >>> import torch
        >>> learned = torch.tensor([[0.0, 1.0], [2.0, 1.0], [0.0, 3.0]])
        >>> true = torch.tensor([[0.0, 5.0], [1.0, 2.0], [4.0, 4.0]])
        >>> scores = pair_scores(learned, true)
        >>> scores["accuracy"], scores["decided_pairs"]  # the third pair is a tie
        (0.5, 2)
    """
    if learned_returns.shape != true_returns.shape or learned_returns.shape[-1:] != (2,):
        raise ValueError(
            f"learned and true returns must both be [N, 2], got {tuple(learned_returns.shape)} "
            f"and {tuple(true_returns.shape)}."
        )
    learned_returns, true_returns = learned_returns.double(), true_returns.double()
    learned_gap = learned_returns[:, 1] - learned_returns[:, 0]
    true_gap = true_returns[:, 1] - true_returns[:, 0]
    decided = true_gap.abs() > tie_tol
    agree = learned_gap.sign() == true_gap.sign()
    out = {
        "accuracy": agree[decided].double().mean().item() if decided.any() else math.nan,
        "decided_pairs": int(decided.sum()),
        "pearson_segment": pearson(learned_returns, true_returns),
        "spearman_segment": spearman(learned_returns, true_returns),
    }
    if goal is not None:
        goal = goal.bool()
        one_goal = goal[:, 0] != goal[:, 1]
        goal_first = (learned_gap > 0) == goal[:, 1]
        out["goal_accuracy"] = (
            goal_first[one_goal].float().mean().item() if one_goal.any() else (math.nan)
        )
        out["goal_pairs"] = int(one_goal.sum())
    return out


def reward_scores(
    ensemble: RewardEnsemble,
    pairs: TensorDictBase,
    segments_key: NestedKey = "segments",
    pixels_key: NestedKey | None = None,
    action_key: NestedKey = "action",
    true_reward_key: NestedKey = "true_reward",
    goal_key: NestedKey | None = "goal",
    tie_tol: float = 1e-6,
    chunk: int = 1024,
) -> dict[str, float]:
    """:func:`pair_scores` of the ensemble's mean reward on pairs ``[N]`` of segments.

    The segments (``[N, 2, T]`` under ``segments_key``) hold the frames, actions,
    the true per-step reward and, if ``goal_key`` is present, a per-step goal flag.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_pref import RewardEnsemble
        >>> segments = TensorDict(pixels=torch.zeros(6, 2, 4, 1, 36, 36, dtype=torch.uint8),
        ...                       true_reward=torch.rand(6, 2, 4), batch_size=[6, 2, 4])
        >>> scores = reward_scores(RewardEnsemble((1, 36, 36), num_members=2),
        ...                        TensorDict(segments=segments, batch_size=[6]))
        >>> sorted(scores)[:3]
        ['accuracy', 'decided_pairs', 'pearson_segment']
    """
    learned = segment_returns(ensemble, pairs, segments_key, pixels_key, action_key, chunk)
    true, goal = true_returns(pairs, segments_key, true_reward_key, goal_key)
    return pair_scores(learned, true, goal, tie_tol)


def segment_returns(
    ensemble: RewardEnsemble,
    pairs: TensorDictBase,
    segments_key: NestedKey = "segments",
    pixels_key: NestedKey | None = None,
    action_key: NestedKey = "action",
    chunk: int = 1024,
) -> torch.Tensor:
    """The ensemble's mean-reward return of each segment of pairs ``[N]``: ``[N, 2]``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_pref import RewardEnsemble
        >>> segments = TensorDict(pixels=torch.zeros(3, 2, 4, 1, 36, 36, dtype=torch.uint8),
        ...                       batch_size=[3, 2, 4])
        >>> pairs = TensorDict(segments=segments, batch_size=[3])
        >>> segment_returns(RewardEnsemble((1, 36, 36), num_members=2), pairs).shape
        torch.Size([3, 2])
    """
    segments = pairs.get(segments_key)
    return ensemble_rewards(ensemble, segments, pixels_key, action_key, chunk=chunk).sum(-1)


def true_returns(
    pairs: TensorDictBase,
    segments_key: NestedKey = "segments",
    true_reward_key: NestedKey = "true_reward",
    goal_key: NestedKey | None = "goal",
) -> tuple[torch.Tensor, torch.Tensor | None]:
    """Each segment's true return ``[N, 2]``, and whether it reaches the goal ``[N, 2]``
    (None where the segments hold no ``goal_key``): what :func:`pair_scores` compares with.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> segments = TensorDict(true_reward=torch.tensor([[[1.0, 2.0], [0.0, 5.0]]]),
        ...                       goal=torch.tensor([[[False, False], [False, True]]]),
        ...                       batch_size=[1, 2, 2])
        >>> true, goal = true_returns(TensorDict(segments=segments, batch_size=[1]))
        >>> true.tolist(), goal.tolist()
        ([[3.0, 5.0]], [[False, True]])
    """
    segments = pairs.get(segments_key)
    true = segments.get(true_reward_key).reshape(segments.batch_size).float().sum(-1)
    goal = None
    if goal_key is not None and goal_key in segments.keys(True, True):
        goal = segments.get(goal_key).reshape(segments.batch_size).any(-1)
    return true, goal


def step_scores(learned: torch.Tensor, true: torch.Tensor) -> dict[str, float]:
    """Per-step correlations of learned and true rewards (flat tensors of equal size).

    Examples:
        >>> import torch
        >>> scores = step_scores(torch.tensor([1.0, 2.0, 3.0, 5.0]), torch.tensor([0.0, 1, 2, 3]))
        >>> round(scores["pearson_step"], 3), round(scores["spearman_step"], 3)
        (0.983, 1.0)
    """
    return {"pearson_step": pearson(learned, true), "spearman_step": spearman(learned, true)}
