"""A learned reward's sensitivity to its episodes' static background (the recovery study).

The reward is scored on held-out episodes as they are and with the pixels that never
change over the episode perturbed three ways: ``noise`` (uniform +-25 grey levels),
``shift`` (+40) and ``distractor`` (a mid-grey square where the background is static).
:func:`invariance_scores` reports each mean absolute change of the per-step reward, in
units of the reward's own spread, beside the per-step agreement with the true reward.
"""

from __future__ import annotations

import torch
from tensordict import TensorDict

from torchrl_pref.feedback.scores import step_scores
from torchrl_pref.modules.inference import ensemble_rewards

#: The background perturbations, in the order the study's tables show them.
PERTURBATIONS = ("noise", "shift", "distractor")


def step_rewards(ensemble, pixels: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
    """The ensemble's mean reward of each step of an episode ``[T]`` (frames ``[T, C, H, W]``)."""
    steps = TensorDict(pixels=pixels, action=action, batch_size=pixels.shape[:1])
    return ensemble_rewards(ensemble, steps, chunk=2048)


def static_mask(pixels: torch.Tensor) -> torch.Tensor:
    """Pixels ``[H, W]`` that never change over an episode ``[T, C, H, W]``.

    Examples:
        >>> frames = torch.zeros(3, 1, 2, 2, dtype=torch.uint8)
        >>> frames[1, 0, 0, 0] = 9
        >>> static_mask(frames).tolist()
        [[False, True], [True, True]]
    """
    return (pixels.amax(0) == pixels.amin(0)).all(0)


def perturb(
    pixels: torch.Tensor, mask: torch.Tensor, kind: str, generator: torch.Generator
) -> torch.Tensor:
    """The episode's frames with its static background (``mask`` pixels only) perturbed.

    Examples:
        >>> frames = torch.full((2, 1, 4, 4), 100, dtype=torch.uint8)
        >>> mask = torch.zeros(4, 4, dtype=torch.bool)
        >>> mask[0] = True
        >>> out = perturb(frames, mask, "shift", torch.Generator())
        >>> out[0, 0, 0].tolist(), out[0, 0, 1].tolist()
        ([140, 140, 140, 140], [100, 100, 100, 100])
    """
    if kind not in PERTURBATIONS:
        raise ValueError(f"Unknown perturbation {kind!r}; expected one of {PERTURBATIONS}.")
    frames = pixels.clone().short()
    if kind == "noise":
        noise = torch.randint(-25, 26, frames.shape[1:], generator=generator).short()
        frames = torch.where(mask, frames + noise, frames)
    elif kind == "shift":
        frames = torch.where(mask, frames + 40, frames)
    else:  # a mid-grey square where the background is static
        size = max(3, pixels.shape[-1] // 10)
        free = torch.nn.functional.max_pool2d((~mask).float()[None, None], size, 1)[0, 0] == 0
        spots = free.nonzero()
        if spots.numel():
            y, x = spots[torch.randint(spots.shape[0], (1,), generator=generator)][0].tolist()
            frames[..., y : y + size, x : x + size] = 128
    return frames.clamp(0, 255).to(torch.uint8)


def invariance_scores(
    ensemble, episodes: list[TensorDict], generator: torch.Generator
) -> dict[str, float]:
    """Per-step agreement with the true reward (``step_scores``) over ``episodes`` (each with
    ``pixels``, ``action``, ``true_reward``), and ``invariance_<kind>``: the mean absolute
    change of the per-step reward under each of :data:`PERTURBATIONS`, over the reward's
    standard deviation (0: the background is ignored)."""
    learned, true = [], []
    changes: dict[str, list[torch.Tensor]] = {kind: [] for kind in PERTURBATIONS}
    for episode in episodes:
        r = step_rewards(ensemble, episode["pixels"], episode["action"])
        learned.append(r)
        true.append(episode["true_reward"])
        mask = static_mask(episode["pixels"])
        for kind in PERTURBATIONS:
            frames = perturb(episode["pixels"], mask, kind, generator)
            changes[kind].append((step_rewards(ensemble, frames, episode["action"]) - r).abs())
    step_learned, step_true = torch.cat(learned), torch.cat(true)
    out = step_scores(step_learned, step_true)
    scale = step_learned.std().clamp_min(1e-8)
    for kind in PERTURBATIONS:
        out[f"invariance_{kind}"] = (torch.cat(changes[kind]).mean() / scale).item()
    return out
