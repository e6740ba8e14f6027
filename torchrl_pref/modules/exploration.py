"""The seed phase's policies: held random actions, then the agent's policy."""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.data import Bounded
from torchrl.envs.utils import ExplorationType, set_exploration_type


class HeldRandomPolicy(TensorDictModuleBase):
    """Uniform random actions, each held for ``repeat`` steps: temporally extended noise.

    Independent uniform actions average out: in MountainCarContinuous they never
    reached the flag in 20 episodes here, while actions held for 20 steps reached it
    in 18 of 20 (``python`` check in docs/recipe.md). A new action is drawn every
    ``repeat`` steps and at every episode start (``is_init``), per env of a batch.

    Args:
        action_spec: a bounded TorchRL action spec (one env's, unbatched).
        repeat: steps each action is held; 1 is the usual uniform random policy.
        generator: the draws' random generator (torch's global one if None).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl.data import Bounded
        >>> policy = HeldRandomPolicy(Bounded(-1.0, 1.0, (1,)), repeat=3)
        >>> td = TensorDict(is_init=torch.tensor([True]))
        >>> first = policy(td)["action"].clone()
        >>> td["is_init"] = torch.tensor([False])
        >>> [policy(td)["action"].equal(first) for _ in range(3)]  # held for 3 steps in all
        [True, True, False]
    """

    def __init__(
        self, action_spec: Bounded, repeat: int = 1, generator: torch.Generator | None = None
    ) -> None:
        super().__init__()
        if repeat < 1:
            raise ValueError(f"repeat must be >= 1, got {repeat}.")
        self.action_spec, self.repeat, self.generator = action_spec, repeat, generator
        self.in_keys, self.out_keys = ["is_init"], ["action"]
        self._action: torch.Tensor | None = None
        self._age: torch.Tensor | None = None

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        batch = tensordict.batch_size
        low = self.action_spec.space.low.to(tensordict.device)
        high = self.action_spec.space.high.to(tensordict.device)
        fresh = low + (high - low) * torch.rand(
            (*batch, *low.shape),
            generator=self.generator,
            device=self.generator.device if self.generator is not None else None,
        ).to(low.device)
        if self._action is None or self._action.shape != fresh.shape:
            self._action, self._age = fresh, torch.zeros(batch, dtype=torch.long)
        assert self._age is not None  # set together with _action
        start = tensordict.get("is_init", None)
        redraw = self._age >= self.repeat
        if start is not None:
            redraw = redraw | start.reshape(batch).cpu()
        mask = redraw.reshape(*batch, *([1] * low.ndim)).to(fresh.device)
        self._action = torch.where(mask, fresh, self._action)
        self._age = torch.where(redraw, 0, self._age) + 1
        return tensordict.set("action", self._action.clone())


class SeedStepsThenPolicy(TensorDictModuleBase):
    """A policy that takes seed steps first, then hands over to ``policy``: one module.

    For collectors that keep their own copy of the policy in another process or on
    another machine (TorchRL's ``RayCollector``), and one collector for the whole run
    on any backend: an episode under way when the seed steps end goes on under the
    policy. Each copy counts the steps it takes itself and switches after
    ``seed_steps``, with no message from the learner. During the seed steps the policy
    runs too, deterministically (it draws no random number, so the seed actions do not
    depend on it), so every step writes the same keys, and ``seed``'s action replaces
    its action. The count is a Python attribute, not a buffer: the learner's weight
    updates (parameters and buffers) leave each copy's count alone.

    Args:
        seed: the seed-step policy (e.g. :class:`HeldRandomPolicy`).
        policy: the policy after the seed steps; its parameters are this module's.
        seed_steps: calls of this module (steps of its env, all envs of a batch at
            once) that take ``seed``'s action.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from tensordict.nn import TensorDictModule
        >>> from torchrl.data import Bounded
        >>> policy = TensorDictModule(torch.nn.Linear(2, 1), ["observation"], ["action"])
        >>> seeded = SeedStepsThenPolicy(HeldRandomPolicy(Bounded(-1.0, 1.0, (1,))), policy, 2)
        >>> td = TensorDict(observation=torch.zeros(2), is_init=torch.tensor([False]))
        >>> [seeded(td.clone())["action"].equal(policy(td.clone())["action"]) for _ in range(3)]
        [False, False, True]
    """

    def __init__(self, seed: TensorDictModuleBase, policy: TensorDictModuleBase, seed_steps: int):
        super().__init__()
        if seed_steps < 0:
            raise ValueError(f"seed_steps must be >= 0, got {seed_steps}.")
        self.seed, self.policy, self.seed_steps = seed, policy, seed_steps
        self.in_keys = list(dict.fromkeys([*policy.in_keys, *seed.in_keys]))
        self.out_keys = list(policy.out_keys)
        self.steps = 0

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        if self.steps < self.seed_steps:
            with set_exploration_type(ExplorationType.DETERMINISTIC):
                tensordict = self.policy(tensordict)
            tensordict.set("action", self.seed(tensordict.copy())["action"])
        else:
            tensordict = self.policy(tensordict)
        self.steps += 1
        return tensordict
