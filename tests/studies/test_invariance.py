"""A reward's sensitivity to the static background (torchrl_pref.studies.invariance)."""

from __future__ import annotations

import math

import pytest
import torch
from tensordict import TensorDict

from torchrl_pref import RewardEnsemble
from torchrl_pref.studies.invariance import (
    PERTURBATIONS,
    invariance_scores,
    perturb,
    static_mask,
)


def moving_square(steps: int = 5, size: int = 20) -> torch.Tensor:
    pixels = torch.full((steps, 1, size, size), 100, dtype=torch.uint8)
    for t in range(steps):
        pixels[t, 0, 5:8, 2 + t : 5 + t] = 250  # a moving object
    return pixels


def test_background_perturbations_touch_only_static_pixels():
    pixels = moving_square()
    mask = static_mask(pixels)
    assert not mask[5:8, 2:9].any() and mask[15:, :].all()
    generator = torch.Generator().manual_seed(0)
    for kind in PERTURBATIONS:
        out = perturb(pixels, mask, kind, generator)
        assert torch.equal(out[..., ~mask], pixels[..., ~mask]), kind  # the object is untouched
        assert not torch.equal(out, pixels), kind
    with pytest.raises(ValueError, match="Unknown perturbation"):
        perturb(pixels, mask, "blur", generator)


def test_an_episode_without_static_pixels_is_left_alone_and_scores_zero():
    """Every pixel changes over the episode: nothing is perturbed, so noise and shift change
    no reward (invariance 0); the scores are the reward's own, per step."""
    torch.manual_seed(0)
    pixels = torch.randint(0, 256, (6, 1, 36, 36), dtype=torch.uint8)
    pixels[0], pixels[1] = 0, 255  # every pixel takes two values
    episode = TensorDict(
        pixels=pixels, action=torch.zeros(6, 1), true_reward=torch.arange(6.0), batch_size=[6]
    )
    scores = invariance_scores(
        RewardEnsemble((1, 36, 36), num_members=1), [episode], torch.Generator()
    )
    assert scores["invariance_noise"] == 0.0 and scores["invariance_shift"] == 0.0
    assert {f"invariance_{k}" for k in PERTURBATIONS} | {"pearson_step"} <= set(scores)
    assert math.isfinite(scores["spearman_step"])
