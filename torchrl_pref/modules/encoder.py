"""Pixel encoder and random-shift augmentation for a policy that sees pixels (DrQ-style)."""

from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import nn

from torchrl_pref.modules.reward import drq_cnn


class PixelEncoder(nn.Module):
    """DrQ's encoder: four 3x3 convolutions, a linear layer, LayerNorm and tanh.

    Reads uint8 (or [0, 1] float) frames ``[*B, C, H, W]`` and returns features
    ``[*B, feature_dim]``. In the recipe it runs outside ``SACLoss``: placed inside the
    actor and the critic it would be copied and run once per network.

    Args:
        frame_shape: ``(C, H, W)`` of the frames.
        feature_dim: size of the features (DrQ uses 50).

    Examples:
        >>> import torch
        >>> encoder = PixelEncoder((3, 84, 84))
        >>> encoder(torch.zeros(4, 3, 84, 84, dtype=torch.uint8)).shape
        torch.Size([4, 50])
    """

    def __init__(self, frame_shape: Sequence[int], feature_dim: int = 50) -> None:
        super().__init__()
        if len(frame_shape) != 3:
            raise ValueError(f"frame_shape must be (C, H, W), got {tuple(frame_shape)}.")
        self.frame_shape = tuple(frame_shape)
        self.convs = drq_cnn(frame_shape[0])
        with torch.no_grad():
            flat = self.convs(torch.zeros(1, *frame_shape)).shape[-1]
        self.head = nn.Sequential(
            nn.Linear(flat, feature_dim), nn.LayerNorm(feature_dim), nn.Tanh()
        )

    def forward(self, frames: torch.Tensor) -> torch.Tensor:
        if tuple(frames.shape[-3:]) != self.frame_shape:
            raise ValueError(
                f"frames must end with shape {self.frame_shape}, got {tuple(frames.shape)}."
            )
        batch = frames.shape[:-3]
        x = frames.reshape(-1, *self.frame_shape)
        x = x.float() / 255.0 if not x.is_floating_point() else x
        return self.head(self.convs(x - 0.5)).reshape(*batch, -1)


def random_shift(
    frames: torch.Tensor, pad: int = 4, generator: torch.Generator | None = None
) -> torch.Tensor:
    """DrQ's random shift: replicate-pad by ``pad`` pixels, then crop back at a random offset.

    Each frame of ``[N, C, H, W]`` gets its own integer shift in ``[-pad, pad]`` along
    both axes; the dtype is kept (uint8 frames stay uint8).

    Examples:
        >>> import torch
        >>> frames = torch.arange(16, dtype=torch.uint8).reshape(1, 1, 4, 4)
        >>> random_shift(frames, pad=0).equal(frames)
        True
        >>> random_shift(torch.zeros(8, 3, 84, 84, dtype=torch.uint8)).shape
        torch.Size([8, 3, 84, 84])
    """
    if frames.ndim != 4:
        raise ValueError(f"frames must be [N, C, H, W], got shape {tuple(frames.shape)}.")
    if pad < 0:
        raise ValueError(f"pad must be >= 0, got {pad}.")
    if pad == 0:
        return frames
    n, _, h, w = frames.shape
    dtype = frames.dtype
    padded = F.pad(frames.float(), (pad, pad, pad, pad), mode="replicate")
    offsets = torch.randint(
        0, 2 * pad + 1, (n, 2), generator=generator, device=generator.device if generator else None
    ).to(frames.device)
    rows = (offsets[:, 0, None] + torch.arange(h, device=frames.device))[:, None, :, None]
    cols = (offsets[:, 1, None] + torch.arange(w, device=frames.device))[:, None, None, :]
    batch = torch.arange(n, device=frames.device)[:, None, None, None]
    channels = torch.arange(frames.shape[1], device=frames.device)[None, :, None, None]
    return padded[batch, channels, rows, cols].to(dtype)
