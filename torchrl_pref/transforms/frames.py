"""PrepareFrames: rendered HWC frames -> uint8 CHW frames of the reward model's size."""

from __future__ import annotations

from collections.abc import Sequence

import cv2
import numpy as np
import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torchrl.data import Bounded, TensorSpec
from torchrl.envs.transforms import ObservationTransform
from torchrl.envs.transforms.utils import _set_missing_tolerance


class PrepareFrames(ObservationTransform):
    """Resizes rendered frames with OpenCV and lays them out channels-first, staying uint8.

    Input ``[*B, H, W, 3]`` uint8 (what gymnasium, dm_control and Meta-World
    render), output ``[*B, C, size, size]`` uint8 with ``C = 1`` (grayscale) or 3.
    OpenCV's area interpolation is used for downscaling: torchvision (and so
    TorchRL's ``Resize``) does not import beside the CPU build of torch.

    Args:
        size: output height and width (84 in the paper's preprocessing).
        grayscale: convert to one luminance channel.
        flip: turn the frame by 180 degrees (Meta-World renders upside down).
        in_keys: frame entries. Defaults to ``["pixels"]``.
        out_keys: where the prepared frames go. Defaults to ``in_keys``.

    Examples:
        >>> import torch
        >>> frames = torch.zeros(2, 400, 600, 3, dtype=torch.uint8)
        >>> PrepareFrames(size=84)._apply_transform(frames).shape
        torch.Size([2, 3, 84, 84])
    """

    def __init__(
        self,
        size: int = 84,
        grayscale: bool = False,
        flip: bool = False,
        in_keys: Sequence[NestedKey] | None = None,
        out_keys: Sequence[NestedKey] | None = None,
    ) -> None:
        in_keys = ["pixels"] if in_keys is None else list(in_keys)
        out_keys = list(in_keys) if out_keys is None else list(out_keys)
        super().__init__(in_keys=in_keys, out_keys=out_keys)
        if size < 1:
            raise ValueError(f"size must be >= 1, got {size}.")
        self.size, self.grayscale, self.flip = size, grayscale, flip

    @property
    def channels(self) -> int:
        return 1 if self.grayscale else 3

    def _prepare(self, frame: np.ndarray) -> np.ndarray:
        if self.flip:
            frame = frame[::-1, ::-1]
        if frame.shape[:2] != (self.size, self.size):
            frame = cv2.resize(
                np.ascontiguousarray(frame), (self.size, self.size), interpolation=cv2.INTER_AREA
            )
        if self.grayscale:
            frame = cv2.cvtColor(np.ascontiguousarray(frame), cv2.COLOR_RGB2GRAY)[..., None]
        return frame

    def _apply_transform(self, frames: torch.Tensor) -> torch.Tensor:
        if frames.dtype != torch.uint8 or frames.ndim < 3 or frames.shape[-1] != 3:
            raise ValueError(
                f"{type(self).__name__} expects uint8 RGB frames [*B, H, W, 3], "
                f"got {tuple(frames.shape)} {frames.dtype}."
            )
        batch = frames.shape[:-3]
        flat = frames.reshape(-1, *frames.shape[-3:]).cpu().numpy()
        out = np.stack([self._prepare(frame) for frame in flat]) if len(flat) else flat
        prepared = torch.from_numpy(np.ascontiguousarray(out)).permute(0, 3, 1, 2).contiguous()
        return prepared.reshape(*batch, self.channels, self.size, self.size).to(frames.device)

    def _reset(
        self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase
    ) -> TensorDictBase:
        with _set_missing_tolerance(self, True):
            return self._call(tensordict_reset)

    def transform_observation_spec(self, observation_spec: TensorSpec) -> TensorSpec:
        for in_key, out_key in zip(self.in_keys, self.out_keys, strict=True):
            spec = observation_spec[in_key]
            shape = (*spec.shape[:-3], self.channels, self.size, self.size)
            observation_spec[out_key] = Bounded(
                0, 255, shape, dtype=torch.uint8, device=spec.device
            )
        return observation_spec
