"""Small, fast, deterministic pixel environments for the test-suite."""

from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase


def textured_background(height: int, width: int, channels: int, seed: int = 0) -> torch.Tensor:
    """A fixed uint8 texture ``[C, H, W]`` (stripes plus noise) that never moves."""
    gen = torch.Generator().manual_seed(seed)
    noise = torch.randint(0, 60, (channels, height, width), generator=gen)
    rows = torch.arange(height).view(1, -1, 1)
    stripes = ((rows // 4) % 2) * 60
    return (noise + stripes + 40).clamp(0, 255).to(torch.uint8)


class MovingSquareEnv(EnvBase):
    """A bright square moved by a 2-D action over a static textured background.

    Observations: ``pixels`` uint8 ``[C, H, W]`` and ``position`` float ``[2]``
    (row, column of the square's top-left corner). The reward is the square's
    column divided by the width (moving right pays). Episodes end after
    ``max_steps`` steps (truncation).
    """

    def __init__(
        self,
        size: int = 32,
        channels: int = 3,
        square: int = 6,
        max_steps: int = 20,
        device: str | torch.device = "cpu",
    ) -> None:
        super().__init__(device=device, batch_size=torch.Size([]))
        self.size, self.channels, self.square, self.max_steps = size, channels, square, max_steps
        self.background = textured_background(size, size, channels).to(self.device)
        self.observation_spec = Composite(
            pixels=Bounded(0, 255, (channels, size, size), dtype=torch.uint8, device=self.device),
            position=Unbounded((2,), device=self.device),
            step_count=Unbounded((1,), dtype=torch.int64, device=self.device),
        )
        self.action_spec = Bounded(-1.0, 1.0, (2,), device=self.device)
        self.reward_spec = Unbounded((1,), device=self.device)
        flag = Categorical(2, (1,), dtype=torch.bool, device=self.device)
        self.full_done_spec = Composite(
            done=flag.clone(), terminated=flag.clone(), truncated=flag.clone(), device=self.device
        )
        self._generator = torch.Generator()

    def _render(self, position: torch.Tensor) -> torch.Tensor:
        frame = self.background.clone()
        row, col = (int(v) for v in position.round().tolist())
        frame[:, row : row + self.square, col : col + self.square] = 255
        return frame

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        limit = self.size - self.square
        position = torch.randint(0, limit + 1, (2,), generator=self._generator).float()
        return TensorDict(
            pixels=self._render(position),
            position=position.to(self.device),
            step_count=torch.zeros(1, dtype=torch.int64, device=self.device),
            done=torch.zeros(1, dtype=torch.bool, device=self.device),
            terminated=torch.zeros(1, dtype=torch.bool, device=self.device),
            truncated=torch.zeros(1, dtype=torch.bool, device=self.device),
            device=self.device,
        )

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        limit = self.size - self.square
        move = (tensordict["action"] * 3).round()
        position = (tensordict["position"] + move).clamp(0, limit)
        step_count = tensordict["step_count"] + 1
        truncated = step_count >= self.max_steps
        return TensorDict(
            pixels=self._render(position),
            position=position,
            step_count=step_count,
            reward=(position[1:] / self.size).to(self.device),
            done=truncated.clone(),
            terminated=torch.zeros_like(truncated),
            truncated=truncated,
            device=self.device,
        )

    def _set_seed(self, seed: int | None) -> None:
        self._generator.manual_seed(0 if seed is None else seed)
