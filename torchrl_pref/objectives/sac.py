"""One SAC update on TorchRL's ``SACLoss``, for a state policy or a pixel policy.

A state policy's batch goes through ``SACLoss`` whole. A pixel policy keeps its DrQ
encoder outside the loss (DrQ-v2's arrangement): both frames randomly shifted, the
critic's loss training the encoder, the actor reading detached features and the target
the encoder's features without gradient. ``benchmarks/loop.py`` and ``benchmarks/sac.py``
time this same step.
"""

from __future__ import annotations

from typing import cast

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModule
from torchrl.objectives import SACLoss, TargetNetUpdater

from torchrl_pref.modules.encoder import random_shift


def pixel_sac_losses(
    loss: SACLoss, encoder: TensorDictModule, batch: TensorDictBase
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """SAC's actor, Q-value and temperature losses for a pixel policy whose encoder sits
    outside ``SACLoss`` (DrQ-v2 style).

    Both frames are randomly shifted; the critic's loss trains the encoder, the actor
    reads detached features, and the target reads the encoder's features without
    gradient.

    Args:
        loss: the ``SACLoss`` over ``"embedding"``.
        encoder: maps ``"pixels"`` to ``"embedding"`` (its ``module`` is applied to both
            frames of the transition).
        batch: transitions with ``"pixels"`` and ``("next", "pixels")``; the embeddings
            are written into it.
    """
    net = encoder.module
    batch["embedding"] = net(random_shift(batch["pixels"]))
    with torch.no_grad():
        batch["next", "embedding"] = net(random_shift(batch["next", "pixels"]))
    loss_qvalue, _ = loss.qvalue_v2_loss(batch)
    detached = TensorDict(embedding=batch["embedding"].detach(), batch_size=batch.batch_size)
    loss_actor, metadata = loss.actor_loss(detached)
    loss_alpha = loss.alpha_loss(metadata["log_prob"]).mean()
    return loss_actor, loss_qvalue, loss_alpha


def sac_update(
    loss: SACLoss,
    optimizer: torch.optim.Optimizer,
    target_updater: TargetNetUpdater,
    batch: TensorDictBase,
    encoder: TensorDictModule | None = None,
) -> dict[str, float]:
    """One gradient step on the sum of SAC's three losses, then the target networks' update.

    Args:
        loss: TorchRL's ``SACLoss``.
        optimizer: over the loss's parameters (and the encoder's, for a pixel policy).
        target_updater: the target networks' update (``SoftUpdate``), stepped once.
        batch: a sample of transitions.
        encoder: a pixel policy's encoder (:func:`pixel_sac_losses`); ``None``: the
            batch's ``"observation"`` goes through ``loss`` whole.

    Returns:
        ``train/loss_qvalue`` and ``train/alpha`` (the temperature after the step's loss).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from tensordict.nn import NormalParamExtractor, TensorDictModule
        >>> from torch import nn
        >>> from torchrl.data import Bounded
        >>> from torchrl.modules import MLP, ProbabilisticActor, TanhNormal, ValueOperator
        >>> from torchrl.objectives import SACLoss, SoftUpdate
        >>> spec = Bounded(-1.0, 1.0, shape=(1,))
        >>> actor = ProbabilisticActor(
        ...     TensorDictModule(nn.Sequential(MLP(in_features=3, out_features=2, num_cells=[8]),
        ...                                    NormalParamExtractor()),
        ...                      in_keys=["observation"], out_keys=["loc", "scale"]),
        ...     in_keys=["loc", "scale"], spec=spec, distribution_class=TanhNormal)
        >>> qvalue = ValueOperator(MLP(in_features=4, out_features=1, num_cells=[8]),
        ...                        in_keys=["observation", "action"])
        >>> loss = SACLoss(actor, qvalue, action_spec=spec)
        >>> batch = TensorDict({
        ...     "observation": torch.randn(4, 3), "action": torch.rand(4, 1) * 2 - 1,
        ...     ("next", "observation"): torch.randn(4, 3), ("next", "reward"): torch.ones(4, 1),
        ...     ("next", "done"): torch.zeros(4, 1, dtype=torch.bool),
        ...     ("next", "terminated"): torch.zeros(4, 1, dtype=torch.bool),
        ... }, batch_size=[4])
        >>> optimizer = torch.optim.Adam(loss.parameters(), lr=3e-4)
        >>> metrics = sac_update(loss, optimizer, SoftUpdate(loss, tau=0.005), batch)
        >>> sorted(metrics)
        ['train/alpha', 'train/loss_qvalue']
    """
    if encoder is None:
        out = loss(batch)
        losses = out["loss_actor"], out["loss_qvalue"], out["loss_alpha"]
    else:
        losses = pixel_sac_losses(loss, encoder, batch)
    optimizer.zero_grad()
    cast(torch.Tensor, sum(losses)).backward()  # sum starts from 0: a tensor all the same
    optimizer.step()
    target_updater.step()
    return {"train/loss_qvalue": losses[1].item(), "train/alpha": loss.log_alpha.exp().item()}
