"""PreferenceLoss: PEBBLE's Bradley-Terry loss plus the invariance loss of Verma & Kambhampati."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import torch
import torch.nn.functional as F
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torchrl.objectives import LossModule

from torchrl_pref.modules.reward import RewardEnsemble, RewardModel
from torchrl_pref.transforms.motion_mask import MotionMaskAugment

Reduction = Literal["mean", "sum", "none"]


class PreferenceLoss(LossModule):
    """``lambda_CE * L_CE + lambda_I * L_I`` for a reward ensemble trained from preferences.

    The input is a batch of labelled pairs: the two segments under ``segments``
    (batch ``[B, 2, T]``, holding the reward model's ``in_keys``: ``pixels
    [B, 2, T, C, H, W]``, the ``action [B, 2, T, A]`` when the ensemble reads one,
    and optionally ``is_init``) and ``label [B]`` in ``[0, 1]``, the probability
    that segment 1 is preferred (0.5: equally good).

    Two layouts:

    * ``[B]``: every member trains on the same ``B`` pairs;
    * ``[E, B]``: slice ``e`` holds member ``e``'s own pairs, as B-Pref trains its
      ensemble (each member draws its own permutation of the labelled pairs;
      :class:`~torchrl_pref.RewardTrainer` builds these batches).

    * ``L_CE`` is the Bradley-Terry cross-entropy on the summed per-step rewards,
      with soft labels, for every ensemble member.
    * With ``augment`` (a :class:`MotionMaskAugment`), the ``K`` augmented copies
      of both segments form ``K`` extra pairs with the same label in the same
      ``L_CE`` batch, and ``L_I(tau) = mean_k || R(tau) - R(tau_g^k) ||_2`` (the
      L2 norm over the segment's per-step rewards) for both segments of every
      pair and every member.
    * ``augment=None`` is exactly PEBBLE's loss.

    Members' losses are summed (each member's gradient is that of its own loss);
    pairs are averaged (``reduction="mean"``). Callers sum the ``loss_*`` entries.

    Args:
        reward_model: a ``TensorDictModule`` whose ``in_keys`` (frames first, e.g.
            ``pixels`` and ``action``) are read inside ``segments`` and whose first
            ``out_key`` holds the per-member rewards ``[*S, E]``, as
            :class:`~torchrl_pref.RewardModel` does; a :class:`RewardEnsemble` is
            wrapped in a ``RewardModel``.
        augment: the augmentation, or None for plain PEBBLE.
        lambda_ce: weight of ``L_CE`` (paper: 1.0).
        lambda_inv: weight of ``L_I`` (paper: 0.6).
        inv_grad_through_original: if False, ``R(tau)`` is detached in ``L_I`` so
            only the augmented rewards move towards the originals (the paper is
            silent; default True: both sides).
        reduction: ``"mean"``, ``"sum"`` or ``"none"`` over pairs.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_pref import MotionMaskAugment, PreferenceLoss, RewardEnsemble
        >>> ensemble = RewardEnsemble((3, 48, 48), action_dim=1, num_members=2)
        >>> loss = PreferenceLoss(ensemble, augment=MotionMaskAugment(sigmas=(1.0,)))
        >>> loss.in_keys
        [('segments', 'pixels'), ('segments', 'action'), 'label']
        >>> pairs = TensorDict(
        ...     segments=TensorDict(
        ...         pixels=torch.randint(0, 256, (4, 2, 5, 3, 48, 48), dtype=torch.uint8),
        ...         action=torch.zeros(4, 2, 5, 1), batch_size=[4, 2, 5]),
        ...     label=torch.tensor([0.0, 1.0, 0.5, 1.0]), batch_size=[4])
        >>> out = loss(pairs)
        >>> sorted(k for k in out.keys() if k.startswith("loss_"))
        ['loss_ce', 'loss_inv']
        >>> total = out["loss_ce"] + out["loss_inv"]
        >>> out["accuracy_member"].shape
        torch.Size([2])
        >>> per_member = torch.stack([pairs, pairs])  # [E, B]: member e's own pairs
        >>> loss(per_member)["accuracy_member"].shape
        torch.Size([2])
    """

    @dataclass
    class _AcceptedKeys:
        """Tensordict keys the loss reads; change them with ``set_keys``.

        The frames and actions are read inside ``segments`` under the reward
        model's own ``in_keys``.

        Attributes:
            segments: sub-tensordict with the two segments, batch ``[B, 2, T]``.
            label: probability that segment 1 is preferred, ``[B]``.
        """

        segments: NestedKey = "segments"
        label: NestedKey = "label"

    tensor_keys: _AcceptedKeys
    default_keys = _AcceptedKeys
    out_keys = ("loss_ce", "loss_inv")

    def __init__(
        self,
        reward_model: RewardModel | RewardEnsemble,
        augment: MotionMaskAugment | None = None,
        lambda_ce: float = 1.0,
        lambda_inv: float = 0.6,
        inv_grad_through_original: bool = True,
        reduction: Reduction = "mean",
    ) -> None:
        super().__init__()
        if isinstance(reward_model, RewardEnsemble):
            reward_model = RewardModel(reward_model)
        if not isinstance(reward_model, TensorDictModuleBase):
            raise TypeError(
                "reward_model must be a TensorDictModule (e.g. a RewardModel) or a "
                f"RewardEnsemble, got {type(reward_model).__name__}."
            )
        if reduction not in ("mean", "sum", "none"):
            raise ValueError(f"Unknown reduction={reduction!r}; expected 'mean', 'sum' or 'none'.")
        for name, value in (("lambda_ce", lambda_ce), ("lambda_inv", lambda_inv)):
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                raise TypeError(f"{name} must be a number, got {type(value).__name__} {value!r}.")
            if not math.isfinite(value) or value < 0:
                raise ValueError(f"{name} must be finite and >= 0, got {value}.")
        if augment is not None and augment.time_dim not in (-1, 2):
            raise ValueError(
                f"augment must treat the segment's time as its last batch dim (time_dim=-1), "
                f"got time_dim={augment.time_dim}."
            )
        if augment is not None and augment.in_keys[0] != reward_model.in_keys[0]:
            raise ValueError(
                f"augment reads '{augment.in_keys[0]}' but the reward model reads its frames "
                f"from '{reward_model.in_keys[0]}': give both the same frames key."
            )
        self.reward_model = reward_model
        self.augment = augment
        self.lambda_ce = float(lambda_ce)
        self.lambda_inv = float(lambda_inv)
        self.inv_grad_through_original = inv_grad_through_original
        self.reduction = reduction

    @property
    def functional(self) -> bool:
        return False

    @property
    def in_keys(self) -> list[NestedKey]:
        """Absolute keys read from the pairs: the model's inputs inside segments, the label."""
        segments = self.tensor_keys.segments
        prefix = segments if isinstance(segments, tuple) else (segments,)
        inside = [
            (*prefix, *(key if isinstance(key, tuple) else (key,)))
            for key in self.reward_model.in_keys
        ]
        return [*inside, self.tensor_keys.label]

    @property
    def _rewards_key(self) -> NestedKey:
        model = self.reward_model
        return model.member_rewards_key if isinstance(model, RewardModel) else model.out_keys[0]

    def _member_rewards(self, inputs: TensorDictBase, each: bool) -> torch.Tensor:
        """Per-step rewards ``[..., E]``; with ``each``, member ``e`` reads ``inputs[e]``."""
        model = self.reward_model
        if each and isinstance(model, RewardModel):
            return model(inputs, each_member=True).get(self._rewards_key).movedim(0, -1)
        rewards = model(inputs).get(self._rewards_key)
        if not each:
            return rewards
        if rewards.shape[-1] != rewards.shape[0]:
            raise ValueError(
                f"pairs [E, B] need one batch per member: the model gives {rewards.shape[-1]} "
                f"members' rewards for {rewards.shape[0]} batches."
            )
        # A generic module scores every slice with every member: keep member e on slice e.
        return torch.stack([rewards[e, ..., e] for e in range(rewards.shape[0])], dim=-1)

    def _segment_rewards(
        self, segments: TensorDictBase, each: bool
    ) -> tuple[torch.Tensor, torch.Tensor | None]:
        """Per-step rewards ``[N, 2, T, E]`` and, with ``augment``, ``[N, 2, T, K, E]``.

        ``segments`` has batch ``[N, 2, T]`` or, with ``each``, ``[E, N, 2, T]``.
        """
        keys = list(self.reward_model.in_keys)
        missing = [key for key in keys if key not in segments.keys(True, True)]
        if missing:
            raise KeyError(
                f"the reward model reads {missing} inside '{self.tensor_keys.segments}'; "
                f"missing from its entries {sorted(map(str, segments.keys(True, True)))}."
            )
        inputs = segments.select(*keys)
        if self.augment is None:
            return self._member_rewards(inputs, each), None
        flat = segments.reshape(-1, *segments.batch_size[-2:])
        augmented = self.augment(flat.select(*self._augment_inputs(flat)).clone(False))
        copies = augmented.get(self.augment.out_keys[0])  # [n, 2, T, K, C, H, W]
        copies = copies.reshape(*segments.batch_size, *copies.shape[-4:])
        k = copies.shape[-4]
        # One forward over originals and copies: batch [..., 2, T, 1 + K].
        frames = inputs.get(keys[0])
        both = TensorDict(
            {keys[0]: torch.cat([frames.unsqueeze(-4), copies], dim=-4)},
            batch_size=[*segments.batch_size, 1 + k],
        )
        for key in keys[1:]:
            value = inputs.get(key)
            rest = value.shape[segments.batch_dims :]
            both.set(key, value.unsqueeze(segments.batch_dims).expand(*both.batch_size, *rest))
        rewards = self._member_rewards(both, each)
        return rewards[:, :, :, 0], rewards[:, :, :, 1:]

    def _augment_inputs(self, segments: TensorDictBase) -> list[NestedKey]:
        assert self.augment is not None  # called only once an augment is known to be set
        keys = [self.augment.in_keys[0]]
        for flag in (self.augment.init_key, self.augment.done_key):
            if flag in segments.keys(True, True):
                keys.append(flag)
        return keys

    def _check(self, tensordict: TensorDictBase) -> tuple[TensorDictBase, torch.Tensor, bool]:
        keys = self.tensor_keys
        members = getattr(self.reward_model, "num_members", None)
        segments = tensordict.get(keys.segments, None)
        if segments is None:
            raise KeyError(
                f"'{keys.segments}' (the pair's two segments) not found in {tensordict}."
            )
        batch = tensordict.batch_size
        if len(batch) not in (1, 2) or (
            len(batch) == 2 and members is not None and batch[0] != members
        ):
            raise ValueError(
                f"pairs must have batch [B] (shared by the members) or [E={members}, B] "
                f"(one batch per member), got {tuple(batch)}."
            )
        each = len(batch) == 2
        if segments.batch_dims != len(batch) + 2 or segments.batch_size[len(batch)] != 2:
            raise ValueError(
                f"'{keys.segments}' must have batch [*B, 2, T] with B={tuple(batch)}, got "
                f"{tuple(segments.batch_size)}."
            )
        if segments.batch_size[-1] == 0 or batch.numel() == 0:
            raise ValueError(
                f"'{keys.segments}' holds no steps or no pairs: batch {tuple(segments.batch_size)}."
            )
        label = tensordict.get(keys.label, None)
        if label is None:
            raise KeyError(f"'{keys.label}' not found in {tensordict}.")
        label = label.reshape(batch) if label.numel() == batch.numel() else label
        if label.shape != batch:
            raise ValueError(
                f"'{keys.label}' must have shape {tuple(batch)}, got {tuple(label.shape)}."
            )
        label = label.float()
        bad = ~torch.isfinite(label) | (label < 0) | (label > 1)
        if bad.any():
            positions = bad.nonzero().tolist()
            raise ValueError(
                f"'{keys.label}' must be finite and lie in [0, 1] (P[segment 1 preferred]); "
                f"pairs at {positions[:8]} have {label[bad][:8].tolist()}."
            )
        return segments, label, each

    def _reduce(self, values: torch.Tensor) -> torch.Tensor:
        """Reduce per-pair, per-member values ``[N, ..., E]`` to a scalar (members summed)."""
        per_member = values.reshape(-1, values.shape[-1])
        if self.reduction == "sum":
            return per_member.sum()
        return per_member.mean(0).sum()

    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        segments, label, each = self._check(tensordict)
        rewards, aug_rewards = self._segment_rewards(segments, each)  # pairs first, E last
        members = rewards.shape[-1]
        # target [N, E]: member e's label of its own pair n
        target = (label.t() if each else label.unsqueeze(-1)).to(rewards.device)
        target = target.expand(rewards.shape[0], members)

        returns = rewards.sum(2)  # [N, 2, E]
        logits = returns[:, 1] - returns[:, 0]  # [N, E]: log-odds that segment 1 wins
        ce = F.binary_cross_entropy_with_logits(logits, target, reduction="none")
        decided = (target != 0.5).float()
        correct = ((logits > 0).float() == target.round()).float()

        out = {}
        if aug_rewards is None:
            ce_all = ce.unsqueeze(1)  # [N, 1, E]
            inv = torch.zeros(rewards.shape[0], 2, members, device=rewards.device)
            aug_correct = None
        else:
            aug_returns = aug_rewards.sum(2)  # [N, 2, K, E]
            aug_logits = aug_returns[:, 1] - aug_returns[:, 0]  # [N, K, E]
            aug_target = target.unsqueeze(1).expand_as(aug_logits)
            aug_ce = F.binary_cross_entropy_with_logits(aug_logits, aug_target, reduction="none")
            ce_all = torch.cat([ce.unsqueeze(1), aug_ce], dim=1)  # [N, 1 + K, E]
            original = rewards if self.inv_grad_through_original else rewards.detach()
            gap = original.unsqueeze(3) - aug_rewards  # [N, 2, T, K, E]
            inv = gap.pow(2).sum(2).clamp_min(1e-24).sqrt().mean(2)  # [N, 2, E]
            aug_correct = ((aug_logits > 0).float() == aug_target.round()).float()

        if self.reduction == "none":
            shape = tensordict.batch_size[-1:]
            if each:  # [E, B, ...]: member first, as the input
                ce_all, inv = ce_all.movedim(-1, 0), inv.movedim(-1, 0)
                shape = tensordict.batch_size
            loss_ce = self.lambda_ce * ce_all.reshape(*shape, *ce_all.shape[len(shape) :])
            loss_inv = self.lambda_inv * inv.reshape(*shape, *inv.shape[len(shape) :])
        else:
            loss_ce = self.lambda_ce * self._reduce(ce_all)
            loss_inv = self.lambda_inv * self._reduce(inv)
        out["loss_ce"] = loss_ce
        out["loss_inv"] = loss_inv

        with torch.no_grad():
            n_decided = decided.sum(0)
            acc_member = (correct * decided).sum(0) / n_decided.clamp_min(1)  # [E]
            out["accuracy_member"] = acc_member
            out["accuracy"] = acc_member.mean()
            out["correct_member"] = (correct * decided).sum(0)
            out["decided_member"] = n_decided
            out["ce_member"] = ce.detach().mean(0)
            out["inv_member"] = inv.detach().mean((0, 1))
            if aug_correct is not None:
                aug_decided = decided.unsqueeze(1).expand_as(aug_correct)
                aug_acc = (aug_correct * aug_decided).sum((0, 1)) / aug_decided.sum(
                    (0, 1)
                ).clamp_min(1)
                out["accuracy_aug_member"] = aug_acc
                out["accuracy_aug"] = aug_acc.mean()
                out["ce_aug_member"] = aug_ce.detach().mean((0, 1))
        return TensorDict(out, batch_size=[])
