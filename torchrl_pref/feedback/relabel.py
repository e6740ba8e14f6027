"""Relabelling: the learned reward written into a replay buffer's reward entry."""

from __future__ import annotations

import time

import torch
from tensordict.utils import NestedKey
from torchrl.data import ReplayBuffer

from torchrl_pref.data.trajectory_store import TrajectoryStore
from torchrl_pref.modules.inference import ensemble_rewards
from torchrl_pref.modules.reward import RewardEnsemble


def check_finite_rewards(rewards: torch.Tensor, what: str = "rewards") -> torch.Tensor:
    """``rewards`` if every one is finite; else a ``ValueError`` counting the others.

    A diverged reward model (a NaN weight) rewards every step NaN: written into SAC's
    buffer, it would turn every critic target and the policy NaN with no error. Call it
    before anything is written.

    Examples:
        >>> rewards = torch.tensor([0.5, float("nan"), float("inf")])
        >>> check_finite_rewards(rewards)  # doctest: +ELLIPSIS
        Traceback (most recent call last):
        ...
        ValueError: 2 of 3 rewards are not finite (NaN or inf): the reward model diverged; ...
    """
    bad = int((~torch.isfinite(rewards)).sum()) if rewards.is_floating_point() else 0
    if bad:
        raise ValueError(
            f"{bad} of {rewards.numel()} {what} are not finite (NaN or inf): the reward "
            "model diverged; nothing was written."
        )
    return rewards


def relabel(
    replay_buffer: ReplayBuffer,
    store: TrajectoryStore,
    ensemble: RewardEnsemble,
    reward_key: NestedKey = ("next", "reward"),
    pixels_key: NestedKey | None = None,
    action_key: NestedKey = "action",
    normalise: bool = False,
    nonpositive: bool = False,
    chunk: int = 4096,
) -> tuple[float, tuple[float, float] | None]:
    """Rewrite every stored transition's reward with the ensemble's; correct once wrapped.

    The replay buffer keeps no frames: it and the trajectory store have the same
    capacity and receive the same steps in the same order, so slot ``i`` of one is
    slot ``i`` of the other, and the frames and actions are read from the store
    (one uint8 frame per step in all). Only ``reward_key`` is written.

    With ``normalise`` the rewards are standardised over the buffer: a tanh-bounded
    model trained on segment sums can rank segments right with per-step differences
    of a few hundredths, which SAC's entropy bonus drowns.

    Non-finite rewards (a diverged model) are refused before any is written
    (:func:`check_finite_rewards`).

    With ``nonpositive`` they are shifted so that the buffer's largest is 0: every
    step costs, the best the least. Where episodes terminate at the goal
    (MountainCar's flag), a learned reward that is positive near the goal makes
    staying alive there worth more than arriving: the policy hovers below the flag
    (measured: tuning runs reached the flag, then turned to pushing for 999 steps
    without arriving). A preference-learned reward is only defined up to such a
    shift, so it costs the ranking nothing.

    Returns:
        The seconds taken and the ``(offset, scale)`` applied as ``(r - offset) /
        scale`` (``offset`` the mean, or the largest reward with ``nonpositive``;
        ``scale`` the std with ``normalise``, else 1), None with neither option;
        new transitions then share it until the next relabelling.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
        >>> from torchrl_pref import RewardEnsemble, TrajectoryStore
        >>> steps = TensorDict(pixels=torch.zeros(30, 1, 36, 36, dtype=torch.uint8),
        ...                    batch_size=[30])
        >>> store, rb = TrajectoryStore(20), TensorDictReplayBuffer(storage=LazyTensorStorage(20))
        >>> store.extend(steps)  # 30 steps into 20 slots: both wrap the same way
        >>> _ = rb.extend(TensorDict({("next", "reward"): torch.zeros(30, 1)}, [30]))
        >>> seconds, stats = relabel(rb, store, RewardEnsemble((1, 36, 36), num_members=2))
        >>> rb[:]["next", "reward"].shape, stats
        (torch.Size([20, 1]), None)
    """
    if replay_buffer.write_count != store.num_written or len(replay_buffer) != len(store):
        raise RuntimeError(
            f"the replay buffer ({replay_buffer.write_count} steps written) and the trajectory "
            f"store ({store.num_written}) are out of step; they must share capacity and "
            "receive the same steps in the same order."
        )
    start = time.perf_counter()
    rewards = ensemble_rewards(
        ensemble, store.storage, pixels_key, action_key, torch.arange(len(store)), chunk
    )
    check_finite_rewards(rewards, "relabelled rewards")
    stats = None
    if (normalise or nonpositive) and rewards.numel():
        offset = rewards.max().item() if nonpositive else rewards.mean().item()
        scale = rewards.std().clamp_min(1e-6).item() if normalise else 1.0
        stats = (offset, scale)
        rewards = (rewards - offset) / scale
    # Storage slots [0, len) are exactly the live transitions, wrapped or not. They are
    # written through the storage's view: Storage.set on slots already written counts
    # them as new ones in torchrl 0.15 (len grows; tests/feedback/test_relabel.py keeps a strict
    # xfail reproduction so we learn when that is fixed).
    live = replay_buffer.storage.get(slice(0, len(store)))
    target = live.get(reward_key)
    target.copy_(rewards.reshape(target.shape).to(target.device))
    return time.perf_counter() - start, stats
