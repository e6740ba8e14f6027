"""The slot-for-slot contract between the SAC replay buffer and the trajectory store.

Every collected step is written to both, in the same order: the replay buffer keeps
what SAC reads (state, action, flags; the learned reward in ``("next", "reward")``),
the :class:`~torchrl_pref.TrajectoryStore` keeps the frame the reward model reads and
what queries show. Slot ``i`` of one is slot ``i`` of the other, which is what lets
:func:`~torchrl_pref.relabel` rewrite the buffer's rewards from the store's frames
without a copy of the frames in the buffer.

Examples:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> batch = TensorDict({
    ...     "pixels": torch.zeros(2, 3, 1, 4, 4, dtype=torch.uint8),
    ...     "observation": torch.zeros(2, 3, 2), "action": torch.zeros(2, 3, 1),
    ...     "is_init": torch.zeros(2, 3, 1, dtype=torch.bool),
    ...     ("next", "observation"): torch.zeros(2, 3, 2),
    ...     ("next", "reward"): torch.ones(2, 3, 1),
    ...     ("next", "done"): torch.zeros(2, 3, 1, dtype=torch.bool),
    ...     ("next", "terminated"): torch.zeros(2, 3, 1, dtype=torch.bool),
    ...     ("next", "truncated"): torch.zeros(2, 3, 1, dtype=torch.bool),
    ... }, batch_size=[2, 3])  # [envs, T], as a collector gives it
    >>> streams, data = streams_and_steps(batch)
    >>> store_steps = segment_steps(streams, first_step=0)
    >>> buffer_steps = transitions(data)
    >>> store_steps["step_id"].tolist()  # step t of env e goes to slot 2 t + e (time-major)
    [[0, 2, 4], [1, 3, 5]]
    >>> "pixels" in buffer_steps.keys(), buffer_steps["true_reward"].sum().item()
    (False, 6.0)
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from tensordict import TensorDictBase


def streams_and_steps(batch: TensorDictBase) -> tuple[TensorDictBase, TensorDictBase]:
    """A collector's batch as ``[envs, T]`` streams and as steps ``[envs * T]`` in the order
    the trajectory store writes them (time-major), so the SAC buffer stays slot for slot."""
    streams = batch if batch.ndim == 2 else batch.unsqueeze(0)
    return streams, streams.transpose(0, 1).reshape(-1)


def transitions(
    data: TensorDictBase,
    store_frame: tuple[str, ...] = ("pixels",),
    pixels: bool = False,
    entropy_encoder: Callable[[torch.Tensor], torch.Tensor] | None = None,
) -> TensorDictBase:
    """What the SAC buffer keeps of collected steps: state, action, flags, true reward.

    The frame the reward model reads (``store_frame``) stays in the trajectory store,
    slot for slot (see :func:`torchrl_pref.relabel`); a pixel policy also keeps the other
    frame of the transition here and, for the state entropy, the random encoder's
    features of the frame after the action. The learned reward goes to
    ``("next", "reward")``.
    """
    out = data.select(
        "observation",
        "action",
        ("next", "observation"),
        ("next", "done"),
        ("next", "terminated"),
        ("next", "truncated"),
    )
    out["true_reward"] = data["next", "reward"]
    out["next", "reward"] = torch.zeros_like(data["next", "reward"])
    if pixels:
        other = ("next", "pixels") if store_frame == ("pixels",) else ("pixels",)
        out[other] = data[other]
    if entropy_encoder is not None:
        with torch.no_grad():
            out["next", "entropy_features"] = entropy_encoder(data["next", "pixels"])
    return out


def segment_steps(
    data: TensorDictBase, first_step: int, store_frame: tuple[str, ...] = ("pixels",)
) -> TensorDictBase:
    """What the trajectory store keeps for queries: the reward model's frame, the action,
    the state at the same time, the true reward and whether the step reached the goal.

    ``step_id`` numbers the run's steps from ``first_step`` (names segments in exports);
    ``data`` is ``[T]`` or ``[envs, T]`` (numbered in the store's time-major order).
    """
    out = data.select("action", "is_init", ("next", "done"))
    ids = torch.arange(first_step, first_step + data.numel())
    # the store writes [envs, T] time-major: ids follow the write order
    out["step_id"] = ids.reshape(data.shape[::-1]).transpose(0, -1) if data.ndim == 2 else ids
    out["pixels"] = data[store_frame]
    out["observation"] = data[(*store_frame[:-1], "observation")]
    out["true_reward"] = data["next", "reward"].squeeze(-1)
    out["goal"] = reached_goal(data)
    return out


def attach_policy_frames(
    batch: TensorDictBase,
    store,
    frame: tuple[str, ...] | str = "pixels",
    device: torch.device | str | None = None,
) -> TensorDictBase:
    """A pixel policy's SAC sample with the frame the buffer left in the trajectory store.

    :func:`transitions` keeps only the transition's other frame in the buffer; slot ``i``
    of the buffer (``batch["index"]``) is slot ``i`` of ``store``, which holds the one the
    reward model reads. It goes into ``batch`` under ``frame`` (``"pixels"``, or
    ``("next", "pixels")`` where the reward reads the frame after the action).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_pref import TrajectoryStore
        >>> store = TrajectoryStore(capacity=8)
        >>> frames = torch.arange(4, dtype=torch.uint8).view(4, 1, 1, 1).expand(4, 1, 2, 2)
        >>> store.extend(TensorDict(pixels=frames, batch_size=[4]))
        >>> batch = TensorDict({"index": torch.tensor([3, 1])}, batch_size=[2])
        >>> attach_policy_frames(batch, store)["pixels"][:, 0, 0, 0].tolist()
        [3, 1]
    """
    index = batch["index"].cpu()
    pixels = store.storage.get(index)["pixels"]
    batch[frame] = pixels.to(batch.device if device is None else device)
    return batch


def reached_goal(data: TensorDictBase) -> torch.Tensor:
    """Per step: the task was achieved (Meta-World's ``success``; else termination, which
    in MountainCar means the flag). All False for tasks without a goal (quadruped-walk)."""
    if ("next", "success") in data.keys(True):
        return data["next", "success"].reshape(data.shape).bool()
    return data["next", "terminated"].reshape(data.shape).bool()
