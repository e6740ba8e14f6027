"""A learned reward as a TorchRL env transform: any TorchRL pipeline can train on it."""

from __future__ import annotations

import os
from typing import Literal

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey
from torchrl.data import Composite, Unbounded
from torchrl.envs.transforms import Transform

from torchrl_pref.modules.inference import ensemble_rewards
from torchrl_pref.modules.reward import RewardEnsemble

Frame = Literal["before", "after"]


class LearnedReward(Transform):
    """Writes a reward ensemble's reward into ``("next", "reward")`` at every env step.

    The reward is the members' mean, optionally rescaled as ``(r - offset) / scale``
    with the ``stats`` a run normalised its replay buffer with (what
    :func:`torchrl_pref.relabel` returns and :meth:`RewardEnsemble.save` keeps), so an
    env wrapped with it rewards steps exactly as the run's SAC buffer was relabelled.
    ``frame="before"`` reads the frame the action was taken on (PEBBLE's
    ``r(s_t, a_t)``, the recipe's ``reward.frame=before``); ``"after"`` the next one.
    The env's own reward is replaced (keep it under another name with TorchRL's
    ``RenameTransform`` placed before this one if needed).

    Called on a tensordict of transitions (``forward``: a replay buffer's transform, an
    offline batch), it writes ``("next", "reward")`` from the same entries.

    Args:
        ensemble: the reward networks (e.g. ``RewardEnsemble.load(run_dir / "reward_model")``).
        stats: ``(offset, scale)`` or None for the raw mean.
        pixels_key: the frames entry (``uint8`` ``[C, H, W]``, as the ensemble was trained on;
            default: the ensemble's ``input_key``, ``observation`` for a state ensemble).
        action_key: the action entry (read when the ensemble reads actions).
        frame: ``"before"`` or ``"after"``.
        reward_key: where the reward goes, under ``"next"``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> ensemble = RewardEnsemble((1, 36, 36), num_members=2)
        >>> transform = LearnedReward(ensemble, stats=(0.0, 2.0))
        >>> steps = TensorDict(pixels=torch.zeros(5, 1, 36, 36, dtype=torch.uint8),
        ...                    action=torch.zeros(5, 1), batch_size=[5])
        >>> rewards = transform(steps)["next", "reward"]
        >>> rewards.shape, torch.allclose(rewards.squeeze(-1),
        ...                               ensemble(steps["pixels"]).mean(-1) / 2.0)
        (torch.Size([5, 1]), True)
    """

    def __init__(
        self,
        ensemble: RewardEnsemble,
        stats: tuple[float, float] | None = None,
        pixels_key: NestedKey | None = None,
        action_key: NestedKey = "action",
        frame: Frame = "before",
        reward_key: NestedKey = "reward",
    ) -> None:
        if frame not in ("before", "after"):
            raise ValueError(f"frame must be 'before' or 'after', got {frame!r}.")
        if stats is not None:
            offset, scale = (float(v) for v in stats)
            if not (torch.isfinite(torch.tensor([offset, scale])).all() and scale > 0):
                raise ValueError(f"stats must be a finite (offset, scale > 0), got {stats!r}.")
            stats = (offset, scale)
        pixels_key = ensemble.input_key if pixels_key is None else pixels_key
        in_keys = [pixels_key, *([action_key] if ensemble.action_dim else [])]
        super().__init__(in_keys=in_keys, out_keys=[reward_key])
        self.ensemble = ensemble
        self.stats = stats
        self.pixels_key, self.action_key = pixels_key, action_key
        self.frame, self.reward_key = frame, reward_key

    @classmethod
    def load(
        cls,
        directory: str | os.PathLike,
        map_location=None,
        precision: str | None = None,
        **kwargs,
    ) -> LearnedReward:
        """The reward a run saved (``run_dir/reward_model``), with its normalisation, in
        the precision it was trained in unless ``precision`` says otherwise."""
        from torchrl_pref.modules.reward_file import load_reward_model

        ensemble, stats = load_reward_model(directory, map_location, precision)
        return cls(ensemble, stats=stats, **kwargs)

    def _rewards(self, frames: TensorDictBase, actions: TensorDictBase) -> torch.Tensor:
        steps = TensorDict({"inputs": frames.get(self.pixels_key)}, batch_size=frames.batch_size)
        if self.ensemble.action_dim:
            steps["action"] = actions.get(self.action_key)
        return ensemble_rewards(self.ensemble, steps, "inputs", stats=self.stats).unsqueeze(-1)

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        frames = tensordict if self.frame == "before" else next_tensordict
        reward = self._rewards(frames, tensordict)
        next_tensordict.set(self.reward_key, reward.to(next_tensordict.device))
        return next_tensordict

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        frames = tensordict if self.frame == "before" else tensordict.get("next")
        reward = self._rewards(frames, tensordict)
        tensordict.set(("next", self.reward_key), reward.to(tensordict.device))
        return tensordict

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        return next_tensordict  # the reward is written in _step, where the action is known

    def transform_reward_spec(self, reward_spec: Composite) -> Composite:
        reward_spec = reward_spec.clone()
        old = reward_spec.get(self.reward_key, None)
        shape = old.shape if old is not None else (*reward_spec.shape, 1)
        reward_spec.set(
            self.reward_key, Unbounded(shape=shape, dtype=torch.float32, device=reward_spec.device)
        )
        return reward_spec
