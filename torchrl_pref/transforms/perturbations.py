"""What :class:`~torchrl_pref.MotionMaskAugment` does to each region of a frame.

The paper blurs (:class:`GaussianBlur`). A blur keeps a region's colour and its low
frequencies, so a reward model can still read a cue painted there; methods that
generalise across backgrounds perturb more (SODA and SVEA overlay other images, DrAC
jitters colours). Two such perturbations run on the same fused kernel as the blur:

* :class:`ColourJitter`: random brightness, contrast, per-channel gain and shift,
  drawn per frame and copy;
* :class:`RandomOverlay`: the region blended with another frame of the batch or a
  texture from a bank, ``(1 - alpha) * I + alpha * T``.

Each region (``"moving"``, ``"static"``) takes a sequence of them, applied in the fixed
order blur, then jitter, then overlay (the kernel's order; a sequence in another order
is refused rather than silently reordered). :func:`draw_parameters` draws the random
factors; a test or a user can draw them again from the same seed.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import NamedTuple, TypeVar

import torch

REGIONS = ("moving", "static")


@dataclass(frozen=True)
class GaussianBlur:
    """The paper's perturbation: a per-channel Gaussian blur, copy ``k`` with ``sigmas[k]``.

    Its sigmas and kernel sizes are the transform's (``MotionMaskAugment(sigmas=...)``).

    Examples:
        >>> from torchrl_pref.transforms.perturbations import GaussianBlur
        >>> GaussianBlur()
        GaussianBlur()
    """


@dataclass(frozen=True)
class ColourJitter:
    """Random affine colour change of a region, drawn per frame and per copy.

    For a frame with mean ``m`` (over channels and pixels), factors
    ``b ~ U[1 - brightness, 1 + brightness]``, ``c ~ U[1 - contrast, 1 + contrast]``,
    per channel ``g ~ U[1 - colour, 1 + colour]`` and ``o ~ U[-shift, shift]``::

        I' = g * b * (c * I + (1 - c) * m) + o * range

    with ``range`` 255 for uint8 frames and 1 for float frames, clamped to [0, 255]
    for uint8. ``colour`` and ``shift`` change the hue of RGB frames (a warm texture
    can turn cool); on grey frames they act as brightness.

    Args:
        brightness: half-width of the brightness factor's range, in [0, 1].
        contrast: half-width of the contrast factor's range, in [0, 1].
        colour: half-width of each channel's gain range, in [0, 1].
        shift: half-width of each channel's offset, a fraction of the range, in [0, 1].

    Examples:
        >>> from torchrl_pref.transforms.perturbations import ColourJitter
        >>> ColourJitter(brightness=0.5).brightness
        0.5
    """

    brightness: float = 0.4
    contrast: float = 0.4
    colour: float = 0.3
    shift: float = 0.1

    def __post_init__(self) -> None:
        for name in ("brightness", "contrast", "colour", "shift"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and 0.0 <= value <= 1.0):
                raise ValueError(f"ColourJitter.{name} must be a number in [0, 1], got {value!r}.")


@dataclass(frozen=True, eq=False)
class RandomOverlay:
    """A region blended with another image: ``(1 - alpha) * I + alpha * T``.

    ``T`` is, per frame and copy, a frame of the same batch drawn at random
    (``textures=None``: SODA's overlay with the task's own images) or an image of the
    ``textures`` bank ``[M, C, H, W]`` (converted to the frames' dtype; it must match
    their ``C, H, W``). Inside a ``TransformedEnv`` a step's batch holds one frame per
    env: give a bank there.

    Args:
        alpha: the blend weight, a number in (0, 1] or a range ``(low, high)`` drawn
            uniformly per frame and copy; 1 replaces the region.
        textures: the bank, or None for the batch's own frames.

    Examples:
        >>> from torchrl_pref.transforms.perturbations import RandomOverlay
        >>> RandomOverlay(alpha=(0.3, 0.7)).alpha
        (0.3, 0.7)
    """

    alpha: float | tuple[float, float] = 0.5
    textures: torch.Tensor | None = field(default=None, repr=False)

    def __post_init__(self) -> None:
        low, high = self.alpha_range
        if not (0.0 < low <= high <= 1.0):
            raise ValueError(
                f"RandomOverlay.alpha must be in (0, 1] (or a range within it), got {self.alpha!r}."
            )
        bank = self.textures
        if bank is not None and (not isinstance(bank, torch.Tensor) or bank.ndim != 4):
            raise ValueError(
                "RandomOverlay.textures must be a tensor [M, C, H, W], got "
                f"{getattr(bank, 'shape', type(bank).__name__)}."
            )
        if bank is not None and (bank.shape[0] == 0 or bank.dtype == torch.bool):
            raise ValueError(
                f"RandomOverlay.textures must hold at least one image of numbers, got "
                f"shape {tuple(bank.shape)} dtype {bank.dtype}."
            )

    @property
    def alpha_range(self) -> tuple[float, float]:
        if isinstance(self.alpha, (int, float)):
            return float(self.alpha), float(self.alpha)
        if isinstance(self.alpha, Sequence) and len(self.alpha) == 2:
            return float(self.alpha[0]), float(self.alpha[1])
        raise ValueError(
            f"RandomOverlay.alpha must be a number or (low, high), got {self.alpha!r}."
        )


Perturbation = GaussianBlur | ColourJitter | RandomOverlay
_ORDER = (GaussianBlur, ColourJitter, RandomOverlay)


def check_perturbations(
    perturbations: Mapping[str, Sequence[Perturbation]],
) -> dict[str, tuple[Perturbation, ...]]:
    """Validates ``{region: perturbations}``: known regions, known kinds, kernel order.

    Examples:
        >>> from torchrl_pref.transforms.perturbations import (
        ...     ColourJitter, GaussianBlur, check_perturbations)
        >>> check_perturbations({"static": [GaussianBlur(), ColourJitter()]})["static"][1]
        ColourJitter(brightness=0.4, contrast=0.4, colour=0.3, shift=0.1)
    """
    if not isinstance(perturbations, Mapping) or not perturbations:
        raise ValueError(
            f"perturbations must map a region {REGIONS} to perturbations, got {perturbations!r}."
        )
    out = {}
    for region, chain in perturbations.items():
        if region not in REGIONS:
            raise ValueError(f"Unknown region={region!r} in perturbations; expected {REGIONS}.")
        if isinstance(chain, _ORDER):
            chain = (chain,)
        chain = tuple(chain)
        for item in chain:
            if not isinstance(item, _ORDER):
                raise TypeError(
                    f"perturbations[{region!r}] holds {item!r}; expected GaussianBlur, "
                    "ColourJitter or RandomOverlay instances."
                )
        ranks = [_ORDER.index(type(item)) for item in chain]
        if ranks != sorted(set(ranks)):
            names = [type(item).__name__ for item in chain]
            raise ValueError(
                f"perturbations[{region!r}] = {names}: each kind at most once, in the order "
                "GaussianBlur, ColourJitter, RandomOverlay (the order the kernel applies them)."
            )
        if chain:
            out[region] = chain
    return out


_Kind = TypeVar("_Kind", bound="GaussianBlur | ColourJitter | RandomOverlay")


def find(chain: Sequence[Perturbation], kind: type[_Kind]) -> _Kind | None:
    return next((item for item in chain if isinstance(item, kind)), None)


class Parameters(NamedTuple):
    """The random factors of one call, per frame ``n``, copy ``k`` and region ``r``.

    ``gain``/``offset`` ``[N, K, 2, C]`` (float32) are the jitter as one affine map
    (identity where a region has none); ``alpha`` ``[N, K, 2]`` the overlay's weight
    (0 where none); ``source`` ``[N, K]`` (int64) the overlay image's index in
    ``bank`` (frames ``[M, C, H, W]``, the batch's own or the textures).
    """

    gain: torch.Tensor
    offset: torch.Tensor
    alpha: torch.Tensor
    source: torch.Tensor
    bank: torch.Tensor


def draw_parameters(
    chains: Mapping[str, Sequence[Perturbation]],
    frames: torch.Tensor,
    copies: int,
    generator: torch.Generator | None = None,
) -> Parameters:
    """Draws every random factor for ``frames`` ``[N, C, H, W]`` and ``copies`` copies.

    Draws come from ``generator`` (torch's global one if None) in a fixed order: for
    ``"moving"`` then ``"static"``, the jitter's brightness, contrast, gain and shift,
    then the overlay's weight and source. Drawing again after re-seeding gives the
    same factors.

    Examples:
        >>> import torch
        >>> from torchrl_pref.transforms.perturbations import ColourJitter, draw_parameters
        >>> frames = torch.full((4, 3, 8, 8), 100, dtype=torch.uint8)
        >>> p = draw_parameters({"static": [ColourJitter()]}, frames, copies=2)
        >>> p.gain.shape, bool((p.gain[:, :, 0] == 1).all())  # "moving" is left alone
        (torch.Size([4, 2, 2, 3]), True)
    """
    n, channels = frames.shape[:2]
    scale = 255.0 if frames.dtype == torch.uint8 else 1.0
    gain = torch.ones(n, copies, 2, channels)
    offset = torch.zeros(n, copies, 2, channels)
    alpha = torch.zeros(n, copies, 2)
    source = torch.zeros(n, copies, dtype=torch.int64)
    bank = frames[:0]
    mean = None

    def uniform(half: float, *shape: int) -> torch.Tensor:
        return 1.0 + half * (2.0 * torch.rand(*shape, generator=generator) - 1.0)

    for r, region in enumerate(REGIONS):
        chain = chains.get(region, ())
        jitter = find(chain, ColourJitter)
        if jitter is not None:
            if mean is None:
                mean = frames.reshape(n, -1).float().mean(-1).cpu().view(n, 1, 1)
            b = uniform(jitter.brightness, n, copies, 1)
            c = uniform(jitter.contrast, n, copies, 1)
            g = uniform(jitter.colour, n, copies, channels)
            o = (uniform(jitter.shift, n, copies, channels) - 1.0) * scale
            gain[:, :, r] = g * b * c
            offset[:, :, r] = g * b * (1.0 - c) * mean + o
        overlay = find(chain, RandomOverlay)
        if overlay is not None:
            low, high = overlay.alpha_range
            alpha[:, :, r] = low + (high - low) * torch.rand(n, copies, generator=generator)
            bank = frames if overlay.textures is None else overlay.textures
            if bank.shape[1:] != frames.shape[1:]:
                raise ValueError(
                    f"RandomOverlay.textures {tuple(bank.shape)} must match the frames' "
                    f"[C, H, W] {tuple(frames.shape[1:])}."
                )
            source = torch.randint(bank.shape[0], (n, copies), generator=generator)
    bank = bank.to(frames.device, frames.dtype).contiguous()
    return Parameters(gain, offset, alpha, source, bank)


def needs_pointwise(chains: Mapping[str, Sequence[Perturbation]]) -> tuple[bool, bool]:
    """Per region: whether it is jittered or overlaid (not only blurred)."""
    moving, static = (
        any(isinstance(p, (ColourJitter, RandomOverlay)) for p in chains.get(r, ()))
        for r in REGIONS
    )
    return moving, static


def blurs(chains: Mapping[str, Sequence[Perturbation]]) -> tuple[bool, bool]:
    """Per region: whether it is blurred."""
    moving, static = (find(chains.get(r, ()), GaussianBlur) is not None for r in REGIONS)
    return moving, static


def describe(chains: Mapping[str, Sequence[Perturbation]]) -> str:
    """``"moving: GaussianBlur; static: ColourJitter(...)"``, for reprs and logs."""
    return (
        "; ".join(f"{region}: {' + '.join(map(repr, chain))}" for region, chain in chains.items())
        or "nothing"
    )


__all__ = [
    "ColourJitter",
    "GaussianBlur",
    "Parameters",
    "Perturbation",
    "RandomOverlay",
    "check_perturbations",
    "draw_parameters",
]
