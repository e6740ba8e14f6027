"""PreferenceLoss: PEBBLE's Bradley-Terry loss plus the invariance loss of Verma & Kambhampati."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import torch
import torch.nn.functional as F
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey
from torchrl.objectives import LossModule

from torchrl_pref.modules.reward import RewardEnsemble
from torchrl_pref.transforms.motion_mask import MotionMaskAugment

Reduction = Literal["mean", "sum", "none"]


class PreferenceLoss(LossModule):
    """``lambda_CE * L_CE + lambda_I * L_I`` for a reward ensemble trained from preferences.

    The input is a batch ``[B]`` of labelled pairs: the two segments under
    ``segments`` (batch ``[B, 2, T]``, with ``pixels [B, 2, T, C, H, W]``, the
    ``action [B, 2, T, A]`` when the ensemble reads one, and optionally
    ``is_init``) and ``label [B]`` in ``[0, 1]``, the probability that segment 1
    is preferred (0.5: equally good).

    * ``L_CE`` is the Bradley-Terry cross-entropy on the summed per-step rewards,
      with soft labels, for every ensemble member.
    * With ``augment`` (a :class:`MotionMaskAugment`), the ``K`` augmented copies
      of both segments form ``K`` extra pairs with the same label in the same
      ``L_CE`` batch, and ``L_I(tau) = mean_k || R(tau) - R(tau_g^k) ||_2`` (the
      L2 norm over the segment's per-step rewards) for both segments of every
      pair and every member.
    * ``augment=None`` is exactly PEBBLE's loss.

    Members' losses are summed (each member's gradient is that of its own loss);
    pairs are averaged (``reduction="mean"``). An optional ``member_weights``
    entry ``[B, E]`` (e.g. bootstrap counts) weighs the pairs of each member.

    Args:
        reward_model: the :class:`RewardEnsemble` being trained.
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
        >>> pairs = TensorDict(
        ...     segments=TensorDict(
        ...         pixels=torch.randint(0, 256, (4, 2, 5, 3, 48, 48), dtype=torch.uint8),
        ...         action=torch.zeros(4, 2, 5, 1), batch_size=[4, 2, 5]),
        ...     label=torch.tensor([0.0, 1.0, 0.5, 1.0]), batch_size=[4])
        >>> out = loss(pairs)
        >>> sorted(k for k in out.keys() if k.startswith("loss_"))
        ['loss_ce', 'loss_inv']
        >>> out["accuracy_member"].shape
        torch.Size([2])
    """

    @dataclass
    class _AcceptedKeys:
        """Tensordict keys the loss reads; change them with ``set_keys``.

        Attributes:
            segments: sub-tensordict with the two segments, batch ``[B, 2, T]``.
            pixels: frames inside ``segments``.
            action: actions inside ``segments``.
            label: probability that segment 1 is preferred, ``[B]``.
            member_weights: optional per-member pair weights ``[B, E]``.
        """

        segments: NestedKey = "segments"
        pixels: NestedKey = "pixels"
        action: NestedKey = "action"
        label: NestedKey = "label"
        member_weights: NestedKey = "member_weights"

    tensor_keys: _AcceptedKeys
    default_keys = _AcceptedKeys
    out_keys = ("loss_ce", "loss_inv")

    def __init__(
        self,
        reward_model: RewardEnsemble,
        augment: MotionMaskAugment | None = None,
        lambda_ce: float = 1.0,
        lambda_inv: float = 0.6,
        inv_grad_through_original: bool = True,
        reduction: Reduction = "mean",
    ) -> None:
        super().__init__()
        if reduction not in ("mean", "sum", "none"):
            raise ValueError(f"Unknown reduction={reduction!r}; expected 'mean', 'sum' or 'none'.")
        if lambda_ce < 0 or lambda_inv < 0:
            raise ValueError(
                f"lambda_ce and lambda_inv must be >= 0, got {lambda_ce}, {lambda_inv}."
            )
        if augment is not None and augment.time_dim not in (-1, 2):
            raise ValueError(
                f"augment must treat the segment's time as its last batch dim (time_dim=-1), "
                f"got time_dim={augment.time_dim}."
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

    def _segment_rewards(
        self, segments: TensorDictBase
    ) -> tuple[torch.Tensor, torch.Tensor | None]:
        """Per-step rewards ``[B, 2, T, E]`` and, with ``augment``, ``[B, 2, T, K, E]``."""
        keys = self.tensor_keys
        pixels = segments.get(keys.pixels)
        action = segments.get(keys.action, None) if self.reward_model.action_dim else None
        if self.reward_model.action_dim and action is None:
            raise KeyError(
                f"the reward model reads actions but '{keys.action}' is missing from "
                f"'{keys.segments}'."
            )
        if self.augment is None:
            return self.reward_model(pixels, action), None
        augmented = self.augment(segments.select(*self._augment_inputs(segments)).clone(False))
        copies = augmented.get(self.augment.out_keys[0])  # [B, 2, T, K, C, H, W]
        k = copies.shape[3]
        # One forward over originals and copies: [B, 2, T, 1 + K, C, H, W].
        frames = torch.cat([pixels.unsqueeze(3), copies], dim=3)
        actions = None
        if action is not None:
            actions = action.unsqueeze(3).expand(*action.shape[:3], 1 + k, action.shape[-1])
        rewards = self.reward_model(frames, actions)  # [B, 2, T, 1 + K, E]
        return rewards[:, :, :, 0], rewards[:, :, :, 1:]

    def _augment_inputs(self, segments: TensorDictBase) -> list[NestedKey]:
        keys = [self.augment.in_keys[0]]
        for flag in (self.augment.init_key, self.augment.done_key):
            if flag in segments.keys(True, True):
                keys.append(flag)
        return keys

    def _check(self, tensordict: TensorDictBase) -> tuple[TensorDictBase, torch.Tensor]:
        keys = self.tensor_keys
        segments = tensordict.get(keys.segments, None)
        if segments is None:
            raise KeyError(
                f"'{keys.segments}' (the pair's two segments) not found in {tensordict}."
            )
        batch = tensordict.batch_size
        if segments.batch_dims != len(batch) + 2 or segments.batch_size[len(batch)] != 2:
            raise ValueError(
                f"'{keys.segments}' must have batch [*B, 2, T] with B={tuple(batch)}, got "
                f"{tuple(segments.batch_size)}."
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
        if ((label < 0) | (label > 1)).any() or not torch.isfinite(label).all():
            raise ValueError(f"'{keys.label}' must lie in [0, 1] (P[segment 1 preferred]).")
        return segments, label

    def _reduce(self, values: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
        """Reduce per-pair, per-member values ``[..., E]`` (pairs first) with pair weights."""
        members = values.shape[-1]
        flat = values.reshape(-1, members)
        w = weights.reshape(-1, members)
        total = (flat * w).sum(0)
        if self.reduction == "sum":
            return total.sum()
        return (total / w.sum(0).clamp_min(1e-12)).sum()

    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        segments, label = self._check(tensordict)
        batch = tensordict.batch_size
        flat_segments = segments.reshape(-1, *segments.batch_size[-2:])
        rewards, aug_rewards = self._segment_rewards(flat_segments)
        members = rewards.shape[-1]
        flat_label = label.reshape(-1)
        weights = tensordict.get(self.tensor_keys.member_weights, None)
        if weights is None:
            weights = torch.ones(flat_label.shape[0], members, device=rewards.device)
        else:
            weights = weights.reshape(-1, members).to(rewards.device, torch.float32)

        returns = rewards.sum(2)  # [N, 2, E]
        logits = returns[:, 1] - returns[:, 0]  # [N, E]: log-odds that segment 1 wins
        target = flat_label.to(logits.device)[:, None]
        ce = F.binary_cross_entropy_with_logits(logits, target.expand_as(logits), reduction="none")
        decided = (target != 0.5).float().expand_as(logits)
        correct = ((logits > 0).float() == target.round()).float()

        out = {}
        if aug_rewards is None:
            ce_all = ce.unsqueeze(1)  # [N, 1, E]
            inv = torch.zeros(flat_label.shape[0], 2, members, device=rewards.device)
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

        ce_weights = weights.unsqueeze(1).expand_as(ce_all)
        inv_weights = weights.unsqueeze(1).expand_as(inv)
        if self.reduction == "none":
            loss_ce = self.lambda_ce * ce_all.reshape(*batch, *ce_all.shape[1:])
            loss_inv = self.lambda_inv * inv.reshape(*batch, *inv.shape[1:])
        else:
            loss_ce = self.lambda_ce * self._reduce(ce_all, ce_weights)
            loss_inv = self.lambda_inv * self._reduce(inv, inv_weights)
        out["loss_ce"] = loss_ce
        out["loss_inv"] = loss_inv

        with torch.no_grad():
            n_decided = decided.sum(0).clamp_min(1)
            acc_member = (correct * decided).sum(0) / n_decided  # [E]
            out["accuracy_member"] = acc_member
            out["accuracy"] = acc_member.mean()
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
