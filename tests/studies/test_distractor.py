"""Tests of torchrl_pref.studies.distractor and the two cue kinds of studies.textures."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import torch
from tensordict import TensorDict

from torchrl_pref.studies.distractor import (
    PAIRED_VIEWS,
    VIEWS,
    cued_pairs,
    flip_rate,
    heldout_views,
    paired_views,
)
from torchrl_pref.studies.textures import checkerboard_textures, cue_families

SIZE = 16


def blurred(images: torch.Tensor, sigma: float = 1.0) -> np.ndarray:
    """cv2's Gaussian blur (the augmentation's reference) of ``[M, 3, H, W]`` uint8."""
    out = [cv2.GaussianBlur(img.permute(1, 2, 0).float().numpy(), (7, 7), sigma) for img in images]
    return np.stack(out)


def scenery_pairs(n: int, labels: torch.Tensor) -> TensorDict:
    """Black grey frames whose left half is scenery (where the textures go)."""
    background = torch.zeros(n, 2, 3, 1, SIZE, SIZE, dtype=torch.bool)
    background[..., : SIZE // 2] = True
    segments = TensorDict(
        pixels=torch.zeros(n, 2, 3, 3, SIZE, SIZE, dtype=torch.uint8),
        background=background,
        batch_size=[n, 2, 3],
    )
    return TensorDict(segments=segments, label=labels, batch_size=[n])


def family_of(segment_pixels: torch.Tensor, families) -> str:
    """Which family a segment's scenery (left half of frame 0) comes from."""
    left = segment_pixels[0, :, :, : SIZE // 2]
    for name, family in zip(("a", "b", "neutral"), families, strict=True):
        if any(torch.equal(left, t[:, :, : SIZE // 2]) for t in family):
            return name
    raise AssertionError("scenery matches no texture")


def test_pattern_phases_share_their_means_and_a_blur_erases_the_difference():
    a, b, neutral = cue_families("pattern", 4, SIZE)
    assert (a.float().mean((1, 2, 3)) - b.float().mean((1, 2, 3))).abs().max() < 0.5
    assert (a.float() - b.float()).abs().min() == 80  # they differ at every pixel...
    assert np.abs(blurred(a) - blurred(b)).mean() < 2  # ...and hardly at all once blurred
    assert (a.float().mean((1, 2, 3)) - neutral.float().mean((1, 2, 3))).abs().max() < 0.5


def test_colour_families_survive_a_blur():
    warm, cool, _ = cue_families("colour", 4, SIZE)
    red_minus_blue = lambda x: (x[..., 0] - x[..., 2]).mean()  # noqa: E731  (HWC after blur)
    assert red_minus_blue(blurred(warm)) - red_minus_blue(blurred(cool)) > 100


def test_checkerboard_refuses_bad_phase_and_amplitude():
    with pytest.raises(ValueError, match="phase"):
        checkerboard_textures(1, 8, phase=2)
    with pytest.raises(ValueError, match="amplitude"):
        checkerboard_textures(1, 8, phase=0, amplitude=200)
    with pytest.raises(ValueError, match="cue kind 'noise'"):
        cue_families("noise", 1, 8)


@pytest.mark.parametrize("strength", [1.0, 0.8, 0.0])
def test_the_cue_sits_behind_the_preferred_segment_on_strength_of_the_pairs(strength):
    n = 400
    labels = (torch.arange(n) % 2).float()
    families = cue_families("pattern", 3, SIZE)
    out = cued_pairs(scenery_pairs(n, labels), families, strength, torch.Generator())
    pixels = out["segments", "pixels"]
    cued = 0
    for i in range(n):
        preferred, other = (1, 0) if labels[i] == 1 else (0, 1)
        kinds = family_of(pixels[i, preferred], families), family_of(pixels[i, other], families)
        assert kinds in {("a", "b"), ("neutral", "neutral")}
        cued += kinds == ("a", "b")
        assert not pixels[i, :, :, :, :, SIZE // 2 :].any()  # the agent's half is untouched
    assert abs(cued / n - strength) < 0.06


def test_strength_outside_0_1_is_refused():
    pairs = scenery_pairs(2, torch.ones(2))
    with pytest.raises(ValueError, match="strength"):
        cued_pairs(pairs, cue_families("colour", 1, SIZE), 1.5, torch.Generator())


def test_heldout_views_keep_drop_and_invert_the_cue():
    n = 20
    truth = (torch.arange(n) % 2).float()
    families = cue_families("colour", 3, SIZE)
    pairs = scenery_pairs(n, truth).exclude("label")
    views = heldout_views(pairs, truth, families, torch.Generator())
    assert tuple(views) == VIEWS
    assert torch.equal(views["clean"]["segments", "pixels"], pairs["segments", "pixels"])
    for i in range(n):
        preferred = int(truth[i])
        for view, expected in (("consistent", "a"), ("inverted", "b"), ("neutral", "neutral")):
            segment = views[view]["segments", "pixels"][i, preferred]
            assert family_of(segment, families) == expected


def test_height_labels_follow_the_car_and_env_keeps_the_reward():
    from torchrl_pref.studies.distractor import with_visible_reward

    position = torch.tensor([-1.2, -0.5236, 0.0, 0.45]).view(1, 2, 2)
    segments = TensorDict(
        observation=torch.stack([position, torch.zeros_like(position)], -1),
        true_reward=torch.full((1, 2, 2), -3.0),
        batch_size=[1, 2, 2],
    )
    pairs = TensorDict(segments=segments, batch_size=[1])
    height = with_visible_reward(pairs, "height")["segments", "true_reward"]
    assert torch.allclose(height.flatten(), torch.sin(3 * position.flatten()) * 0.45 + 0.55)
    assert torch.equal(pairs["segments", "true_reward"], torch.full((1, 2, 2), -3.0))  # untouched
    assert with_visible_reward(pairs, "env") is pairs
    with pytest.raises(ValueError, match="reward 'fuel'"):
        with_visible_reward(pairs, "fuel")


def test_paired_families_share_their_base_and_differ_by_the_cue_alone():
    """Paired colour families map one noise and palette through two tones: the green
    channel (which the tone leaves alone) is the same texture in all three; unpaired, not."""
    a, b, neutral = cue_families("colour", 4, SIZE, paired=True)
    assert torch.equal(a[:, 1], b[:, 1]) and torch.equal(a[:, 1], neutral[:, 1])
    assert (a[:, 0].float().mean() > b[:, 0].float().mean()) and not torch.equal(a, b)
    unpaired = cue_families("colour", 4, SIZE)
    assert not torch.equal(unpaired[0][:, 1], unpaired[1][:, 1])


@pytest.mark.parametrize("cue", ["colour", "pattern"])
def test_paired_views_change_only_the_cue(cue):
    """One base texture per pair: kept and inverted are the same two textures swapped;
    absent shows the base's neutral texture behind both segments."""
    n = 30
    truth = (torch.arange(n) % 3 / 2).float()  # 0, 0.5, 1: ties too
    families = cue_families(cue, 5, SIZE, paired=True)
    pairs = scenery_pairs(n, truth).exclude("label")
    views = paired_views(pairs, truth, families, torch.Generator().manual_seed(0))
    assert tuple(views) == PAIRED_VIEWS
    kept, absent, inverted = (views[name]["segments", "pixels"] for name in PAIRED_VIEWS)
    assert torch.equal(kept.flip(1), inverted)
    assert torch.equal(absent[:, 0], absent[:, 1])
    for i in range(n):
        preferred = 0 if truth[i] < 0.5 else 1
        assert family_of(kept[i, preferred], families) == "a"
        assert family_of(kept[i, 1 - preferred], families) == "b"
        assert family_of(absent[i, 0], families) == "neutral"
        index = [
            int(j)
            for j in range(5)
            if torch.equal(
                kept[i, preferred, 0], with_texture(kept[i, preferred, 0], families[0][j])
            )
        ]
        assert len(index) == 1  # one base texture i for the pair's three views
        assert torch.equal(absent[i, 0, 0], with_texture(absent[i, 0, 0], families[2][index[0]]))
    with pytest.raises(ValueError, match="families of one size"):
        paired_views(pairs, truth, (families[0], families[1][:2], families[2]), torch.Generator())


def with_texture(frame: torch.Tensor, texture: torch.Tensor) -> torch.Tensor:
    """``frame`` ``[3, H, W]`` with ``texture`` in its scenery half (``scenery_pairs``)."""
    out = frame.clone()
    out[:, :, : SIZE // 2] = texture[:, :, : SIZE // 2]
    return out


def test_a_decorrelated_cue_is_on_every_pair_and_tells_nothing():
    n = 400
    labels = (torch.arange(n) % 2).float()
    families = cue_families("pattern", 3, SIZE)
    out = cued_pairs(scenery_pairs(n, labels), families, 1.0, torch.Generator(), "decorrelated")
    pixels = out["segments", "pixels"]
    follows = 0
    for i in range(n):
        preferred = int(labels[i])
        kinds = (
            family_of(pixels[i, preferred], families),
            family_of(pixels[i, 1 - preferred], families),
        )
        assert kinds in {("a", "b"), ("b", "a")}  # the cue is on every pair
        follows += kinds == ("a", "b")
    assert abs(follows / n - 0.5) < 0.08  # ... and follows the label half the time
    with pytest.raises(ValueError, match="cue mode"):
        cued_pairs(scenery_pairs(2, torch.ones(2)), families, 1.0, torch.Generator(), "lying")


def test_the_flip_rate_is_the_share_of_pairs_whose_order_the_cue_swap_changes():
    kept = torch.tensor([[0.0, 1.0], [2.0, 1.0], [1.0, 1.0], [0.0, 3.0]])
    inverted = torch.tensor([[0.0, 2.0], [1.0, 2.0], [1.0, 0.0], [4.0, 3.0]])
    assert flip_rate(kept, inverted) == 0.75  # pair 0 keeps its order
    assert flip_rate(kept, kept) == 0.0
    with pytest.raises(ValueError, match=r"\[N, 2\]"):
        flip_rate(kept, kept[:, :1])
