"""Simulated teachers: labels from the environment's true reward, with B-Pref's irrationalities."""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey

from torchrl_pref.teachers.base import FeedbackCounts, Teacher

#: Teacher presets: B-Pref's six (Lee et al., 2021), and ``goal``.
#:
#: ``goal`` is the teacher a person watching MountainCar's clips is: it sees whether the
#: car reaches the flag, not the fuel. Returns closer than 5.0 are "equal", and 5.0 is
#: the largest fuel cost of a 50-step segment (0.1 a^2 per step, |a| <= 1), so only
#: reaching the flag (+100) decides a pair. It is MountainCar's (50-step segments);
#: ``oracle`` decides every pair, fuel included.
PRESETS: dict[str, dict[str, float]] = {
    "oracle": {},
    "mistake": {"eps_mistake": 0.1},
    "noisy": {"beta": 1.0},
    "skip": {"eps_skip": 0.1},
    "myopic": {"gamma": 0.9},
    "equal": {"eps_equal": 0.1},
    "goal": {"equal_threshold": 5.0},
}


@dataclass
class _Thresholds:
    skip: float = 0.0
    equal: float = 0.0


class SimulatedTeacher(Teacher):
    """Labels pairs of segments from their true rewards, as B-Pref's simulated teachers do.

    For segments with true returns ``R0`` and ``R1``:

    1. **skip**: a pair whose better return is below the skip threshold is not
       labelled (mask False);
    2. **equal**: a pair with ``|R0 - R1|`` below the equal threshold gets 0.5;
    3. **myopic**: step ``t`` of a length-``T`` segment weighs ``gamma ** (T - 1 - t)``
       in the returns used for the choice;
    4. **rationality**: ``P[1 preferred] = sigmoid(beta * (R1 - R0))``, sampled;
       ``beta`` infinite or <= 0 gives the deterministic choice ``R1 > R0``;
    5. **mistake**: a decided label flips with probability ``eps_mistake``.

    The thresholds scale with the recent mean true return, as in B-Pref:
    ``margin = mean_episode_return * segment_length / episode_length``, then
    ``skip = margin * eps_skip`` and ``equal = margin * eps_equal``. Unlike
    B-Pref, each update starts from the margin, so the thresholds are never
    multiplied by ``eps`` twice. Skipped queries use up the feedback budget, as in
    B-Pref (a query shown costs the teacher's time whether answered or not):
    ``counts.asked`` counts them and is what the budget is compared with;
    ``counts.skipped`` reports them apart.

    Args:
        beta: rationality; ``float("inf")`` (default) or <= 0 is deterministic.
        gamma: myopic discount in (0, 1]; 1 weighs every step equally.
        eps_mistake: probability of flipping a decided label.
        eps_skip: skip threshold as a fraction of the margin.
        eps_equal: equal threshold as a fraction of the margin.
        equal_threshold: a fixed equal threshold on ``|R0 - R1|`` instead of the scaled
            one (a teacher who cannot tell returns apart by less than this).
        reward_key: true per-step rewards ``[B, 2, T]`` or ``[B, 2, T, 1]``.
        seed: seed of the teacher's own random generator.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> teacher = SimulatedTeacher.from_preset("oracle")
        >>> rewards = torch.tensor([[[0.0, 0.0], [1.0, 1.0]], [[2.0, 2.0], [0.0, 1.0]]])
        >>> pairs = TensorDict({("segments", "true_reward"): rewards}, batch_size=[2])
        >>> labels, mask = teacher.label(pairs)
        >>> labels.tolist(), mask.tolist()
        ([1.0, 0.0], [True, True])
    """

    def __init__(
        self,
        beta: float = math.inf,
        gamma: float = 1.0,
        eps_mistake: float = 0.0,
        eps_skip: float = 0.0,
        eps_equal: float = 0.0,
        equal_threshold: float | None = None,
        reward_key: NestedKey = ("segments", "true_reward"),
        seed: int | None = None,
    ) -> None:
        if not 0 < gamma <= 1:
            raise ValueError(f"gamma must lie in (0, 1], got {gamma}.")
        for name, value in (
            ("eps_mistake", eps_mistake),
            ("eps_skip", eps_skip),
            ("eps_equal", eps_equal),
        ):
            if not 0 <= value <= 1:
                raise ValueError(f"{name} must lie in [0, 1], got {value}.")
        if equal_threshold is not None and equal_threshold < 0:
            raise ValueError(f"equal_threshold must be >= 0, got {equal_threshold}.")
        self.beta = float(beta)
        self.gamma = float(gamma)
        self.eps_mistake = float(eps_mistake)
        self.eps_skip = float(eps_skip)
        self.eps_equal = float(eps_equal)
        self.reward_key = reward_key
        self.equal_threshold = equal_threshold
        self.thresholds = _Thresholds(equal=equal_threshold or 0.0)
        self.counts = FeedbackCounts()
        self.generator = torch.Generator()
        if seed is not None:
            self.generator.manual_seed(seed)

    @classmethod
    def from_preset(cls, name: str, **kwargs) -> SimulatedTeacher:
        """A teacher of :data:`PRESETS`: B-Pref's oracle, mistake, noisy, skip, myopic,
        equal, or ``goal`` (MountainCar: only reaching the flag decides). ``kwargs``
        set what the preset leaves free; ``None`` values keep the preset's."""
        if name not in PRESETS:
            raise ValueError(f"Unknown teacher preset {name!r}; expected one of {list(PRESETS)}.")
        given = {k: v for k, v in kwargs.items() if v is not None}
        return cls(**{**PRESETS[name], **given})

    @property
    def deterministic(self) -> bool:
        return math.isinf(self.beta) or self.beta <= 0

    def prepare(
        self, mean_episode_return: float, segment_length: int, episode_length: int | None
    ) -> None:
        """Rescale the skip / equal thresholds to the recent mean true episode return."""
        if episode_length is None:
            raise ValueError("a simulated teacher's thresholds need the episode_length.")
        self.update_thresholds(mean_episode_return, segment_length, episode_length)

    def update_thresholds(
        self, mean_episode_return: float, segment_length: int, episode_length: int
    ) -> None:
        """Rescale the skip / equal thresholds to the recent mean true episode return."""
        margin = float(mean_episode_return) * segment_length / episode_length
        equal = abs(margin) * self.eps_equal
        if self.equal_threshold is not None:
            equal = self.equal_threshold
        self.thresholds = _Thresholds(skip=margin * self.eps_skip, equal=equal)

    def state_dict(self) -> dict:
        """Counters, thresholds and RNG state, for checkpoints."""
        return {
            "counts": dict(vars(self.counts)),
            "thresholds": dict(vars(self.thresholds)),
            "generator": self.generator.get_state(),
        }

    def load_state_dict(self, state: dict) -> None:
        self.counts = FeedbackCounts(**state["counts"])
        self.thresholds = _Thresholds(**state["thresholds"])
        self.generator.set_state(state["generator"])

    def _rewards(self, pairs: TensorDictBase) -> torch.Tensor:
        rewards = pairs.get(self.reward_key, None)
        if rewards is None:
            raise KeyError(f"'{self.reward_key}' (true per-step rewards) not found in {pairs}.")
        if rewards.ndim == 4 and rewards.shape[-1] == 1:
            rewards = rewards.squeeze(-1)
        if rewards.ndim != 3 or rewards.shape[1] != 2:
            raise ValueError(
                f"'{self.reward_key}' must have shape [B, 2, T] or [B, 2, T, 1], "
                f"got {tuple(rewards.shape)}."
            )
        return rewards.double()

    def label(self, pairs: TensorDictBase) -> tuple[torch.Tensor, torch.Tensor]:
        rewards = self._rewards(pairs).cpu()
        batch, _, steps = rewards.shape
        returns = rewards.sum(-1)  # [B, 2]
        keep = torch.ones(batch, dtype=torch.bool)
        if self.thresholds.skip > 0:
            keep = returns.max(-1).values > self.thresholds.skip
        equal = (returns[:, 1] - returns[:, 0]).abs() < self.thresholds.equal
        discount = self.gamma ** torch.arange(steps - 1, -1, -1, dtype=torch.float64)
        seen = (rewards * discount).sum(-1)
        gap = seen[:, 1] - seen[:, 0]
        if self.deterministic:
            labels = (gap > 0).double()
        else:
            labels = torch.bernoulli(torch.sigmoid(self.beta * gap), generator=self.generator)
        flip = torch.rand(batch, generator=self.generator, dtype=torch.float64) < self.eps_mistake
        labels = torch.where(flip, 1 - labels, labels)
        labels = torch.where(equal, torch.full_like(labels, 0.5), labels)
        self.counts.add(asked=batch, labelled=int(keep.sum()), equal=int((equal & keep).sum()))
        return labels.float(), keep
