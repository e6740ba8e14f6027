"""Behaviour policies whose episodes span a task's returns, for offline reward-recovery data.

A reward model is only tested where the data hold successes, near misses and
failures. These controllers are written from the task's state (never its reward)
and made worse by Gaussian action noise: noise 0 succeeds, and as it grows the
episodes turn into near misses, then failures. They are TensorDict modules
(``observation`` in, ``action`` out), so ``env.rollout(steps, policy)`` runs them.
"""

from __future__ import annotations

import numpy as np
import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase


class _NoisyController(TensorDictModuleBase):
    def __init__(self, noise: float, generator: torch.Generator | None = None) -> None:
        super().__init__()
        self.in_keys, self.out_keys = ["observation"], ["action"]
        if noise < 0:
            raise ValueError(f"noise must be >= 0, got {noise}.")
        self.noise, self.generator = noise, generator

    def _act(self, observation: torch.Tensor) -> torch.Tensor:
        raise NotImplementedError

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        action = self._act(td["observation"])
        if self.noise:
            action = action + self.noise * torch.randn(
                action.shape, generator=self.generator, dtype=action.dtype
            )
        td["action"] = action.clamp(-1.0, 1.0)
        return td


class EnergyPolicy(_NoisyController):
    """MountainCar's textbook controller: push along the velocity (pumps energy into the swing).

    Args:
        noise: std of the Gaussian added to the action (then clipped to [-1, 1]).
        generator: the noise's random generator.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> td = TensorDict(observation=torch.tensor([[-0.5, 0.01], [-0.5, -0.02]]), batch_size=[2])
        >>> EnergyPolicy(noise=0.0)(td)["action"]
        tensor([[ 1.],
                [-1.]])
    """

    def _act(self, observation: torch.Tensor) -> torch.Tensor:
        return torch.sign(observation[..., 1:2] + 1e-6)


class MetaWorldScriptedPolicy(_NoisyController):
    """Meta-World's scripted expert for a task (e.g. ``sweep-into-v3``), with action noise.

    Meta-World ships one hand-written controller per task (``metaworld.policies``);
    it reads the 39-dimensional state observation. At noise 0 it solves the task;
    at 0.5 and above, measured on sweep-into, episodes become near misses and failures.

    Args:
        task: the Meta-World task name, ``<name>-v3``.
        noise: std of the Gaussian added to the action (then clipped to [-1, 1]).
        generator: the noise's random generator.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> policy = MetaWorldScriptedPolicy("sweep-into-v3", noise=0.0)
        >>> policy(TensorDict(observation=torch.zeros(39), batch_size=[]))["action"].shape
        torch.Size([4])
    """

    def __init__(self, task: str, noise: float, generator: torch.Generator | None = None) -> None:
        super().__init__(noise, generator)
        from metaworld import policies  # the `envs` extra

        name = "Sawyer" + "".join(p.capitalize() for p in task.removesuffix("-v3").split("-"))
        name += "V3Policy"
        if not hasattr(policies, name):
            raise ValueError(f"Meta-World has no scripted policy for {task!r} ({name}).")
        self.task = task
        self.expert = getattr(policies, name)()

    def _act(self, observation: torch.Tensor) -> torch.Tensor:
        states = observation.detach().cpu().double().reshape(-1, observation.shape[-1]).numpy()
        actions = np.stack([self.expert.get_action(state) for state in states])
        action = torch.as_tensor(actions, dtype=observation.dtype, device=observation.device)
        return action.reshape(*observation.shape[:-1], -1)


def _float64(value) -> torch.Tensor:
    if isinstance(value, torch.Tensor):
        return value.detach().to(torch.float64)
    return torch.tensor(np.array(value, dtype=np.float64))


class LinearPolicy(TensorDictModuleBase):
    """``action = clip(W (observation - mean) / std, low, high)``: what ARS trains.

    Made by :func:`torchrl_pref.studies.random_search.augmented_random_search`; its
    ``state_dict`` holds tensors only (``torch.load(weights_only=True)`` reads it).

    Args:
        weight: ``[action_dim, obs_dim]``.
        mean, std: ``[obs_dim]`` state normalisation.
        low, high: the action bounds (scalars or ``[action_dim]``).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> policy = LinearPolicy(torch.eye(2), torch.zeros(2), torch.ones(2) * 2)
        >>> policy(TensorDict(observation=torch.tensor([1.0, 4.0]), batch_size=[]))["action"]
        tensor([0.5000, 1.0000])
        >>> LinearPolicy.from_state_dict(policy.state_dict()).weight.shape
        torch.Size([2, 2])
    """

    # buffers, registered in __init__
    weight: torch.Tensor
    mean: torch.Tensor
    std: torch.Tensor
    low: torch.Tensor
    high: torch.Tensor

    def __init__(self, weight, mean, std, low=-1.0, high=1.0) -> None:
        super().__init__()
        self.in_keys, self.out_keys = ["observation"], ["action"]
        weight = _float64(weight)
        self.register_buffer("weight", weight)
        self.register_buffer("mean", _float64(mean))
        self.register_buffer("std", _float64(std))
        self.register_buffer("low", _float64(low).expand(weight.shape[0]).clone())
        self.register_buffer("high", _float64(high).expand(weight.shape[0]).clone())
        if self.mean.shape != (weight.shape[1],) or self.std.shape != (weight.shape[1],):
            raise ValueError(
                f"mean and std must be [{weight.shape[1]}] (the weight's columns), "
                f"got {tuple(self.mean.shape)} and {tuple(self.std.shape)}."
            )

    @classmethod
    def from_state_dict(cls, state: dict) -> LinearPolicy:
        return cls(state["weight"], state["mean"], state["std"], state["low"], state["high"])

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        observation = td["observation"]
        action = ((observation.double() - self.mean) / self.std) @ self.weight.T
        action = torch.maximum(torch.minimum(action, self.high), self.low)
        td["action"] = action.to(observation.dtype)
        return td
