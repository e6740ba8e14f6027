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
    By default, the frame the ensemble was trained on (its ``frame_recipe``, which a saved
    model carries); another one is refused.

    Wrapped around an env, it checks the env's specs against the ensemble: the frames
    entry (present, ``uint8`` of the ensemble's ``frame_shape``) and the action's size,
    naming what differs; the frame recipe's size and channels are those of that shape.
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
        frame: ``"before"`` or ``"after"`` (None: the ensemble's ``frame_recipe``, else
            ``"before"``).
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
        frame: Frame | None = None,
        reward_key: NestedKey = "reward",
    ) -> None:
        trained = (ensemble.frame_recipe or {}).get("frame")
        if frame is None:
            frame = trained or "before"
        if frame not in ("before", "after"):
            raise ValueError(f"frame must be 'before' or 'after', got {frame!r}.")
        if trained is not None and frame != trained:
            raise ValueError(
                f"frame={frame!r}: this reward was trained on the frame {trained!r} the "
                f"action (its frame_recipe); it would score other frames than it learned."
            )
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
        for key, where in ((self.pixels_key, frames), (self.action_key, actions)):
            if key == self.action_key and not self.ensemble.action_dim:
                continue
            if key not in where.keys(True, True):
                raise KeyError(
                    f"LearnedReward reads {key!r}, which is not among the entries "
                    f"{sorted(map(str, where.keys(True, True)))}."
                )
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

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        """Checks the env gives the frames the ensemble reads (what :meth:`_step` reads)."""
        spec = observation_spec.get(self.pixels_key, None)
        if spec is None:
            raise KeyError(
                f"LearnedReward reads {self.pixels_key!r}: the env's observations are "
                f"{sorted(map(str, observation_spec.keys(True, True)))}."
            )
        want = self.ensemble.frame_shape
        shape = tuple(spec.shape[len(spec.shape) - len(want) :])
        problems = []
        if shape != want:
            problems.append(f"shape {tuple(spec.shape)} (the ensemble reads {want})")
        if len(want) == 3 and spec.dtype != torch.uint8:
            problems.append(f"dtype {spec.dtype} (the ensemble reads uint8 frames)")
        if problems:
            raise ValueError(
                f"the env's {self.pixels_key!r} has {' and '.join(problems)}{self._recipe_hint()}."
            )
        return observation_spec

    def transform_action_spec(self, action_spec):
        """Checks the env's action has the size the ensemble reads."""
        if not self.ensemble.action_dim:
            return action_spec
        spec = (
            action_spec.get(self.action_key, None)
            if isinstance(action_spec, Composite)
            else action_spec
        )
        if spec is None or spec.shape[-1:] != (self.ensemble.action_dim,):
            got = "none" if spec is None else f"shape {tuple(spec.shape)}"
            raise ValueError(
                f"the env's {self.action_key!r} has {got}; this reward reads actions of "
                f"size {self.ensemble.action_dim}{self._recipe_hint()}."
            )
        return action_spec

    def _recipe_hint(self) -> str:
        recipe = self.ensemble.frame_recipe
        if not recipe:
            return ""
        made = ", ".join(f"{k}={v}" for k, v in recipe.items() if k != "frame")
        return f"; it was trained on frames made with {made}"

    def transform_reward_spec(self, reward_spec: Composite) -> Composite:
        reward_spec = reward_spec.clone()
        old = reward_spec.get(self.reward_key, None)
        shape = old.shape if old is not None else (*reward_spec.shape, 1)
        reward_spec.set(
            self.reward_key, Unbounded(shape=shape, dtype=torch.float32, device=reward_spec.device)
        )
        return reward_spec
