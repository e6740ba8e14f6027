"""RewardTrainer: trains a reward ensemble on labelled pairs the way B-Pref does."""

from __future__ import annotations

import math
import time
from typing import Literal, Protocol

import torch
from tensordict import TensorDictBase

from torchrl_pref.modules.precision import time_precisions
from torchrl_pref.modules.reward import RewardEnsemble
from torchrl_pref.objectives.preference import PreferenceLoss

Sampling = Literal["permutation", "bootstrap"]
SAMPLINGS = ("permutation", "bootstrap")
STOP_RULES = ("original", "augmented")
# Pairs per member in the precision measurement: enough frames per call for the kernels
# a full batch runs (8 pairs of 50 steps: 800 frames and their augmented copies), at a
# fraction of a step's cost.
MEASURE_PAIRS = 8


class PairSource(Protocol):
    """Anything that holds labelled pairs: a :class:`PreferenceBuffer` or a tensordict."""

    def __len__(self) -> int: ...

    def __getitem__(self, index: torch.Tensor) -> TensorDictBase: ...


class RewardTrainer:
    """Epochs over the labelled pairs, each member on its own order, until accurate enough.

    As B-Pref (``train_PEBBLE.py``'s ``learn_reward``, ``reward_model.py``'s
    ``train_reward``):

    * an epoch is ``ceil(N / batch_pairs)`` steps; in each, member ``e`` trains on
      the next ``batch_pairs`` pairs of its own random permutation of the ``N``
      labelled pairs (``sampling="permutation"``), so the members see different
      batches, which is where the ensemble's disagreement comes from;
      ``sampling="bootstrap"`` draws each member's order with replacement instead;
    * the members' losses are summed and take one optimiser step;
    * training stops after the first epoch whose training accuracy (the members'
      mean, on the pairs with a decided label) exceeds ``stop_accuracy``, or after
      ``max_epochs``.

    Where we depart from B-Pref: ties (label 0.5) are left out of that accuracy, as
    they have no right side (B-Pref's counts a tie as label 0, which caps the accuracy
    below 1 when ties are common, so its 0.97 rule may never fire). And
    ``stop_on="augmented"`` lets the augmentation act: with a cue that makes the
    original pairs separable in an epoch or two, the B-Pref rule stops before L_I or
    the augmented pairs moved anything; this rule also asks the augmented pairs'
    accuracy to exceed ``stop_accuracy``. ``stop_accuracy=None`` runs ``max_epochs``.

    Args:
        loss: the :class:`PreferenceLoss` (its reward model must be an ensemble whose
            members' rewards come last, as :class:`~torchrl_pref.RewardModel` gives).
        optimizer: over the reward model's parameters.
        batch_pairs: pairs per member per step (B-Pref: 128).
        max_epochs: the cap (B-Pref's ``reward_update``: 50, 10 for sweep-into).
        stop_accuracy: stop once the epoch's training accuracy exceeds it (B-Pref:
            0.97); ``None`` or above 1 always runs ``max_epochs``.
        stop_on: ``"original"`` (B-Pref: the labelled pairs' accuracy) or
            ``"augmented"`` (that and the augmented pairs' accuracy, the lower of the
            two; the same as ``"original"`` without augmentation).
        sampling: ``"permutation"`` (B-Pref) or ``"bootstrap"``.
        seed: seed of the trainer's own generator (the members' orders).
        device: where batches are sent (default: the reward model's device).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_pref import PreferenceLoss, RewardEnsemble, RewardTrainer
        >>> ensemble = RewardEnsemble((1, 36, 36), num_members=2)
        >>> frames = torch.zeros(40, 2, 3, 1, 36, 36, dtype=torch.uint8)
        >>> frames[:, 1, :, :, :8] = 255  # segment 1 is brighter, and preferred
        >>> pairs = TensorDict(segments=TensorDict(pixels=frames, batch_size=[40, 2, 3]),
        ...                    label=torch.ones(40), batch_size=[40])
        >>> loss = PreferenceLoss(ensemble)
        >>> trainer = RewardTrainer(loss, torch.optim.Adam(ensemble.parameters(), lr=1e-3),
        ...                         batch_pairs=16, max_epochs=20, seed=0)
        >>> metrics = trainer.train(pairs)
        >>> metrics["reward/accuracy"] > 0.97, metrics["reward/epochs"] < 20
        (True, True)
    """

    def __init__(
        self,
        loss: PreferenceLoss,
        optimizer: torch.optim.Optimizer,
        batch_pairs: int = 128,
        max_epochs: int = 50,
        stop_accuracy: float | None = 0.97,
        sampling: Sampling = "permutation",
        seed: int | None = None,
        device: str | torch.device | None = None,
        stop_on: str = "original",
    ) -> None:
        if batch_pairs < 1:
            raise ValueError(f"batch_pairs must be >= 1, got {batch_pairs}.")
        if max_epochs < 1:
            raise ValueError(f"max_epochs must be >= 1, got {max_epochs}.")
        if stop_accuracy is not None and not stop_accuracy > 0:
            raise ValueError(f"stop_accuracy must be > 0 or None, got {stop_accuracy}.")
        if stop_on not in STOP_RULES:
            raise ValueError(f"Unknown stop_on={stop_on!r}; expected one of {STOP_RULES}.")
        if sampling not in SAMPLINGS:
            raise ValueError(f"Unknown sampling={sampling!r}; expected one of {SAMPLINGS}.")
        members = getattr(loss.reward_model, "num_members", None)
        if members is None:
            raise TypeError("the loss's reward model must say its num_members (a RewardModel).")
        self.loss, self.optimizer = loss, optimizer
        self.batch_pairs, self.max_epochs = batch_pairs, max_epochs
        self.stop_accuracy, self.sampling, self.stop_on = stop_accuracy, sampling, stop_on
        self.num_members = members
        self.device = device
        self.generator = torch.Generator()
        if seed is not None:
            self.generator.manual_seed(seed)

    def _device(self) -> torch.device:
        if self.device is not None:
            return torch.device(self.device)
        return next(self.loss.reward_model.parameters()).device

    def _orders(self, n: int) -> torch.Tensor:
        """Each member's order of the ``n`` pairs for one epoch, ``[E, n]``."""
        if self.sampling == "bootstrap":
            return torch.randint(n, (self.num_members, n), generator=self.generator)
        return torch.stack(
            [torch.randperm(n, generator=self.generator) for _ in range(self.num_members)]
        )

    def _batch(self, pairs: PairSource, orders: torch.Tensor, step: int) -> TensorDictBase:
        """Step ``step``'s pairs ``[E, batch_pairs]``, one slice per member, on the device."""
        index = orders[:, step * self.batch_pairs : (step + 1) * self.batch_pairs]
        return pairs[index.reshape(-1)].reshape(*index.shape).to(self._device())

    def _ensemble(self) -> RewardEnsemble | None:
        model = self.loss.reward_model
        ensemble = getattr(model, "ensemble", model)
        return ensemble if isinstance(ensemble, RewardEnsemble) else None

    def measure_precisions(self, pairs: PairSource) -> dict[str, float]:
        """Seconds of this trainer's own step in float32 and in bfloat16.

        The step is what training pays for: the loss on a batch of ``pairs`` as
        :meth:`epoch` draws it (dedupe, the augmentation and the augmented pairs
        included; ``MEASURE_PAIRS`` pairs per member at most), forward and backward,
        the two precisions interleaved
        (:func:`~torchrl_pref.modules.precision.time_precisions`). The weights, the
        optimiser and the trainer's and caller's random streams are left as they were.

        Raises:
            TypeError: the reward model is not a :class:`~torchrl_pref.RewardEnsemble`.
        """
        ensemble = self._ensemble()
        if ensemble is None:
            raise TypeError("only a RewardEnsemble's precision can be measured.")
        n = min(len(pairs), self.batch_pairs, MEASURE_PAIRS)
        batch = self._batch(pairs, torch.arange(n).expand(self.num_members, -1), 0)

        def step(precision: str) -> None:
            with ensemble.running_in(precision):
                out = self.loss(batch)
                (out["loss_ce"] + out["loss_inv"]).backward()
            ensemble.zero_grad(set_to_none=True)

        mode = ensemble.training
        ensemble.train()
        try:
            return time_precisions(step, self._device())
        finally:
            ensemble.train(mode)

    def resolve_precision(self, pairs: PairSource) -> str | None:
        """Resolve the ensemble's ``precision="auto"`` by :meth:`measure_precisions`.

        Called by :meth:`train`, so a run's choice is made on its first training, on
        the run's pairs; a resolved or explicit precision is returned at no cost.

        Returns:
            the precision, or None for a reward model that is not a RewardEnsemble.
        """
        ensemble = self._ensemble()
        if ensemble is None:
            return None

        def key() -> tuple:  # read only where a measurement may be needed
            n = min(len(pairs), self.batch_pairs, MEASURE_PAIRS)
            segments = pairs[torch.arange(n)].get(self.loss.tensor_keys.segments)
            augment = None if self.loss.augment is None else repr(self.loss.augment)
            return ("train", *segments.batch_size, augment, self.loss.lambda_inv)

        return ensemble.resolve_precision(lambda: self.measure_precisions(pairs), key=key)

    def epoch(self, pairs: PairSource) -> dict[str, float]:
        """One pass over the pairs; the epoch's training accuracy and mean losses."""
        n = len(pairs)
        orders = self._orders(n)
        correct = torch.zeros(self.num_members)
        decided = torch.zeros(self.num_members)
        correct_aug = torch.zeros(self.num_members)
        loss_ce = loss_inv = 0.0
        steps = math.ceil(n / self.batch_pairs)
        for step in range(steps):
            out = self.loss(self._batch(pairs, orders, step))
            self.optimizer.zero_grad()
            (out["loss_ce"] + out["loss_inv"]).backward()
            self.optimizer.step()
            correct += out["correct_member"].cpu()
            decided += out["decided_member"].cpu()
            if "accuracy_aug_member" in out:
                correct_aug += (out["accuracy_aug_member"] * out["decided_member"]).cpu()
            loss_ce += out["loss_ce"].item() / steps
            loss_inv += out["loss_inv"].item() / steps
        accuracy = (correct / decided.clamp_min(1)).mean().item() if decided.sum() else math.nan
        metrics = {
            "reward/accuracy": accuracy,
            "reward/loss_ce": loss_ce,
            "reward/loss_inv": loss_inv,
        }
        if self.loss.augment is not None:
            aug = (correct_aug / decided.clamp_min(1)).mean().item() if decided.sum() else math.nan
            metrics["reward/accuracy_aug"] = aug
        return metrics

    def _stop_accuracy_of(self, metrics: dict[str, float]) -> float:
        """The accuracy the stop rule reads (``stop_on``)."""
        accuracy = metrics["reward/accuracy"]
        if self.stop_on == "augmented" and "reward/accuracy_aug" in metrics:
            accuracy = min(accuracy, metrics["reward/accuracy_aug"])
        return accuracy

    def train(self, pairs: PairSource) -> dict[str, float]:
        """Epochs until the stop rule; metrics of the last epoch, the epochs run and seconds."""
        if len(pairs) == 0:
            raise ValueError("no labelled pairs to train the reward model on.")
        start = time.perf_counter()
        self.resolve_precision(pairs)
        self.loss.reward_model.train()
        metrics: dict[str, float] = {}
        epochs = 0
        for epochs in range(1, self.max_epochs + 1):  # noqa: B007  (read after the loop)
            metrics = self.epoch(pairs)
            accuracy = self._stop_accuracy_of(metrics)
            if self.stop_accuracy is not None and accuracy > self.stop_accuracy:
                break
        self.loss.reward_model.eval()
        metrics["reward/epochs"] = epochs
        metrics["time/reward_train"] = time.perf_counter() - start
        return metrics

    def state_dict(self) -> dict:
        return {"generator": self.generator.get_state()}

    def load_state_dict(self, state: dict) -> None:
        self.generator.set_state(state["generator"])
