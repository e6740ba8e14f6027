"""Chunked ensemble inference over a tensordict or a TorchRL storage, without gradients."""

from __future__ import annotations

from typing import Literal

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torchrl.data import Storage

from torchrl_pref.modules.reward import RewardEnsemble

Reduce = Literal["mean", "none"]


@torch.no_grad()
def ensemble_rewards(
    ensemble: RewardEnsemble,
    source: TensorDictBase | Storage,
    pixels_key: NestedKey | None = None,
    action_key: NestedKey = "action",
    index: torch.Tensor | None = None,
    chunk: int = 1024,
    reduce: Reduce = "mean",
    stats: tuple[float, float] | None = None,
) -> torch.Tensor:
    """The learned reward of every step of ``source``, ``chunk`` frames at a time.

    The one place where the package runs a reward ensemble over many frames: the
    relabelling of a replay buffer, the query selectors' preference probabilities
    and the held-out scores all call it, so a chunk of frames is moved to the
    ensemble's device, scored and brought back to the CPU the same way everywhere.

    Args:
        ensemble: the reward networks.
        source: a tensordict of steps with any batch shape ``[*S]`` (e.g. segments
            ``[N, 2, T]``), or a TorchRL ``Storage`` of steps read at ``index``.
        pixels_key: frames entry ``[*S, C, H, W]`` (states ``[*S, D]``); default: the
            ensemble's ``input_key``.
        action_key: action entry ``[*S, A]`` (read when the ensemble reads actions).
        index: storage slots to score (default: ``range(len(source))``); tensordict
            sources are scored whole.
        chunk: frames per forward (bounds the memory).
        reduce: ``"mean"``: the ensemble's reward ``[*S]``; ``"none"``: per member
            ``[*S, E]``.
        stats: ``(offset, scale)`` applied to the ensemble's mean as ``(r - offset) /
            scale`` (what :func:`torchrl_pref.relabel` returns).

    Returns:
        float32 rewards on the CPU.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> ensemble = RewardEnsemble((1, 36, 36), num_members=2)
        >>> steps = TensorDict(pixels=torch.zeros(3, 7, 1, 36, 36, dtype=torch.uint8),
        ...                    batch_size=[3, 7])
        >>> ensemble_rewards(ensemble, steps, chunk=4).shape
        torch.Size([3, 7])
        >>> ensemble_rewards(ensemble, steps, reduce="none").shape
        torch.Size([3, 7, 2])
    """
    if chunk < 1:
        raise ValueError(f"chunk must be >= 1, got {chunk}.")
    if reduce not in ("mean", "none"):
        raise ValueError(f"Unknown reduce={reduce!r}; expected 'mean' or 'none'.")
    if stats is not None and reduce != "mean":
        raise ValueError("stats rescale the ensemble's mean: use them with reduce='mean'.")
    pixels_key = ensemble.input_key if pixels_key is None else pixels_key
    device = next(ensemble.parameters()).device
    if isinstance(source, Storage):
        index = torch.arange(len(source)) if index is None else torch.as_tensor(index)
        shape, total = index.shape, index.numel()
        index = index.reshape(-1)

        def read(start: int) -> TensorDictBase:
            return source.get(index[start : start + chunk])
    else:
        shape, total = source.batch_size, source.batch_size.numel()
        flat = source.reshape(-1)

        def read(start: int) -> TensorDictBase:
            return flat[start : start + chunk]

    out = []
    for start in range(0, total, chunk):
        steps = read(start)
        pixels = steps.get(pixels_key).to(device, non_blocking=True)
        action = steps.get(action_key).to(device) if ensemble.action_dim else None
        rewards = ensemble(pixels, action)
        out.append((rewards.mean(-1) if reduce == "mean" else rewards).float().cpu())
    members = () if reduce == "mean" else (ensemble.num_members,)
    rewards = torch.cat(out) if out else torch.empty(0, *members)
    rewards = rewards.reshape((*shape, *members))  # a tuple: an unbatched step is shape ()
    if stats is not None:
        rewards = (rewards - stats[0]) / stats[1]
    return rewards
