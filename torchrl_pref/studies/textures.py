"""Distractor textures for the reward-recovery study: backgrounds to put behind the agent.

:func:`textures` generates replacement backgrounds (smooth coloured noise, one palette
per texture: nothing is fetched at run time), :func:`composite` puts one behind the
agent where :mod:`torchrl_pref.envs.scenery` says a pixel is scenery, and
:func:`cue_textures` / :func:`with_backgrounds` make the label-correlated cue of the
distractor test. :func:`cue_families` gives the test's two kinds of cue: ``colour``
(warm vs cool smooth textures, which a blur keeps) and ``pattern`` (the two phases of
a 1-pixel checkerboard on the same smooth textures: equal means, which a blur removes).
"""

from __future__ import annotations

import cv2
import numpy as np
import torch
from tensordict import TensorDictBase


def textures(
    count: int, size: int, seed: int = 0, scale: int = 4, tone: str | None = None
) -> torch.Tensor:
    """``count`` procedural RGB textures ``[count, 3, size, size]`` uint8, each its own palette.

    Smooth noise (a ``scale x scale`` random grid, upsampled with cubic
    interpolation, plus a finer octave) mapped through three random colours.
    ``tone="warm"`` draws every colour with red above 128 and blue below, ``"cool"``
    the reverse: two families a reward model can tell apart (the distractor cue).

    Examples:
        >>> t = textures(2, 16, seed=0)
        >>> t.shape, t.dtype, bool((t[0] != t[1]).any())
        (torch.Size([2, 3, 16, 16]), torch.uint8, True)
    """
    if count < 1 or size < 1 or scale < 1:
        raise ValueError(f"count, size and scale must be >= 1, got {count}, {size}, {scale}.")
    if tone not in (None, "warm", "cool"):
        raise ValueError(f"tone must be None, 'warm' or 'cool', got {tone!r}.")
    rng = np.random.default_rng(seed)
    out = np.empty((count, size, size, 3), np.uint8)
    for i in range(count):
        field = np.zeros((size, size), np.float32)
        for octave, weight in ((scale, 1.0), (scale * 3, 0.35)):
            grid = rng.random((octave, octave)).astype(np.float32)
            field += weight * cv2.resize(grid, (size, size), interpolation=cv2.INTER_CUBIC)
        field = (field - field.min()) / max(float(np.ptp(field)), 1e-6)
        palette = rng.integers(0, 256, (3, 3)).astype(np.float32)  # three colours
        if tone is not None:
            high_red = tone == "warm"
            palette[:, 0] = palette[:, 0] / 2 + (128 if high_red else 0)
            palette[:, 2] = palette[:, 2] / 2 + (0 if high_red else 128)
        low, mid, high = palette
        weights = field[..., None]
        colour = np.where(
            weights < 0.5, low + (mid - low) * 2 * weights, mid + (high - mid) * (2 * weights - 1)
        )
        out[i] = colour.clip(0, 255).astype(np.uint8)
    return torch.from_numpy(out).permute(0, 3, 1, 2).contiguous()


def checkerboard_textures(
    count: int, size: int, phase: int, seed: int = 0, amplitude: int = 40
) -> torch.Tensor:
    """Smooth textures with a 1-pixel checkerboard of ``phase`` 0 or 1 added on top.

    The base is :func:`textures` squeezed into ``[amplitude, 255 - amplitude]``, so the
    pattern ``+-amplitude`` never clips: two phases of the same seed have the same mean
    at every scale above 2 pixels, and differ only in their finest frequency, which a
    Gaussian blur of sigma 1 all but removes (gain ``exp(-pi^2)`` per axis).

    Examples:
        >>> a = checkerboard_textures(1, 8, phase=0)
        >>> b = checkerboard_textures(1, 8, phase=1)
        >>> bool(a.float().mean() == b.float().mean()), int((a - b.float()).abs().max())
        (True, 80)
    """
    if phase not in (0, 1):
        raise ValueError(f"phase must be 0 or 1, got {phase!r}.")
    if not 0 < amplitude < 128:
        raise ValueError(f"amplitude must be in (0, 128), got {amplitude!r}.")
    base = textures(count, size, seed=seed).float()
    base = amplitude + base * (255 - 2 * amplitude) / 255
    yy, xx = torch.meshgrid(torch.arange(size), torch.arange(size), indexing="ij")
    sign = 1.0 - 2.0 * ((yy + xx + phase) % 2).float()
    return (base + amplitude * sign).round().clamp(0, 255).to(torch.uint8)


CUE_KINDS = ("colour", "pattern")


def cue_families(
    kind: str, count: int, size: int, paired: bool = False
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The distractor test's textures: ``(family_a, family_b, neutral)``, each ``[count, 3, H, W]``.

    ``family_a`` goes behind the preferred segment, ``family_b`` behind the other;
    ``neutral`` is the cue absent. ``kind="colour"``: warm, cool and any-palette smooth
    textures (issue 13's cue: a blur keeps it). ``kind="pattern"``: one set of smooth
    textures with the checkerboard in phase 0, in phase 1, and without it (the same
    means: a blur of the static pixels removes the cue).

    ``paired=True``: texture ``i`` of the three families is one base texture with the cue
    set three ways, so a view that swaps ``family_a[i]`` for ``family_b[i]`` changes the
    cue and nothing else (:func:`~torchrl_pref.studies.distractor.paired_views`). The
    pattern families are paired already; the colour ones are then drawn from one seed,
    the warm and cool tones mapping the same noise and palette.

    Examples:
        >>> a, b, neutral = cue_families("pattern", 2, 8)
        >>> a.shape, bool((a.float().mean((1, 2, 3)) - b.float().mean((1, 2, 3))).abs().max() < 1)
        (torch.Size([2, 3, 8, 8]), True)
    """
    if kind == "colour":
        seeds = (3, 3, 3) if paired else (1, 2, 3)
        return (
            textures(count, size, seed=seeds[0], tone="warm"),
            textures(count, size, seed=seeds[1], tone="cool"),
            textures(count, size, seed=seeds[2]),
        )
    if kind == "pattern":
        amplitude = 40
        plain = textures(count, size, seed=4).float()
        plain = (amplitude + plain * (255 - 2 * amplitude) / 255).round().to(torch.uint8)
        return (
            checkerboard_textures(count, size, 0, seed=4, amplitude=amplitude),
            checkerboard_textures(count, size, 1, seed=4, amplitude=amplitude),
            plain,
        )
    raise ValueError(f"Unknown cue kind {kind!r}; expected one of {CUE_KINDS}.")


def luminance(texture: torch.Tensor) -> torch.Tensor:
    """RGB textures ``[..., 3, H, W]`` uint8 as grey ``[..., 1, H, W]`` (ITU-R 601 weights).

    Examples:
        >>> luminance(torch.full((3, 2, 2), 100, dtype=torch.uint8))[0].tolist()
        [[100, 100], [100, 100]]
    """
    weights = torch.tensor([0.299, 0.587, 0.114]).view(3, 1, 1)
    return (texture.float() * weights).sum(-3, keepdim=True).round().to(torch.uint8)


def composite(
    pixels: torch.Tensor, background: torch.Tensor, texture: torch.Tensor
) -> torch.Tensor:
    """Frames ``[..., C, H, W]`` with ``texture`` ``[3, H, W]`` where ``background`` is True.

    ``background`` is ``[..., H, W]`` or ``[..., 1, H, W]``; grey frames (``C = 1``) get
    the texture's luminance.

    Examples:
        >>> frames = torch.zeros(2, 1, 4, 4, dtype=torch.uint8)
        >>> mask = torch.zeros(2, 1, 4, 4, dtype=torch.bool)
        >>> mask[..., :2] = True
        >>> out = composite(frames, mask, torch.full((3, 4, 4), 200, dtype=torch.uint8))
        >>> out[0, 0, 0].tolist()
        [200, 200, 0, 0]
    """
    if texture.shape[-2:] != pixels.shape[-2:]:
        raise ValueError(
            f"texture {tuple(texture.shape)} and frames {tuple(pixels.shape)} differ in size."
        )
    if pixels.shape[-3] == 1:
        texture = luminance(texture)
    if background.dim() == pixels.dim() - 1:
        background = background.unsqueeze(-3)
    return torch.where(background, texture.to(pixels.dtype), pixels)


def cue_textures(
    labels: torch.Tensor,
    family_a: torch.Tensor,
    family_b: torch.Tensor,
    generator: torch.Generator | None = None,
    inverted: bool = False,
) -> torch.Tensor:
    """One texture per segment ``[N, 2, 3, H, W]`` that gives the label away (or lies about it).

    The preferred segment of each pair (``labels``: 1 when the second is preferred)
    gets a texture of ``family_a`` and the other one of ``family_b`` (swapped with
    ``inverted``); a tie (0.5) gets a family at random per segment. A reward model
    that learns the cue ranks the inverted pairs wrong.

    Examples:
        >>> a, b = textures(1, 4, seed=0), textures(1, 4, seed=1)
        >>> t = cue_textures(torch.tensor([1.0, 0.0]), a, b)
        >>> torch.equal(t[0, 1], a[0]), torch.equal(t[0, 0], b[0]), torch.equal(t[1, 0], a[0])
        (True, True, True)
    """
    n = labels.shape[0]

    def pick(family: torch.Tensor) -> torch.Tensor:
        return family[torch.randint(len(family), (n,), generator=generator)]

    a, b = pick(family_a), pick(family_b)
    if inverted:
        a, b = b, a
    second_preferred = labels > 0.5
    tie = labels == 0.5
    coin = torch.rand(n, 2, generator=generator) < 0.5
    first = torch.where(second_preferred.view(-1, 1, 1, 1), b, a)
    second = torch.where(second_preferred.view(-1, 1, 1, 1), a, b)
    out = torch.stack([first, second], dim=1)
    if tie.any():
        random_family = torch.where(coin.view(n, 2, 1, 1, 1), a.unsqueeze(1), b.unsqueeze(1))
        out = torch.where(tie.view(-1, 1, 1, 1, 1), random_family, out)
    return out


def with_backgrounds(pairs: TensorDictBase, segment_textures: torch.Tensor) -> TensorDictBase:
    """Query pairs whose ``("segments", "pixels")`` show ``segment_textures`` behind the agent.

    ``segment_textures`` ``[N, 2, 3, H, W]``, one per segment, constant over it; the
    scenery is ``("segments", "background")`` (``[N, 2, T, 1, H, W]``). The other
    entries are shared with ``pairs``, the pixels are new.
    """
    if ("segments", "background") not in pairs.keys(True):
        raise KeyError("The pairs need ('segments', 'background'): scenery masks of each frame.")
    pixels, mask = pairs["segments", "pixels"], pairs["segments", "background"]
    out = pairs.clone(recurse=False)
    out["segments"] = pairs["segments"].clone(recurse=False)
    out["segments", "pixels"] = composite(pixels, mask, segment_textures.unsqueeze(2))
    return out
