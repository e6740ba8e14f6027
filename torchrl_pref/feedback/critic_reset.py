"""PEBBLE's critic reset: a fresh critic once the reward it was trained on is replaced."""

from __future__ import annotations

import torch
from tensordict.nn import TensorDictModuleBase
from torchrl.objectives import SACLoss


def critic_parameters(loss: SACLoss) -> list[torch.Tensor]:
    """The Q-networks' parameters ``loss`` trains (every copy of the ensemble)."""
    return list(loss.qvalue_network_params.flatten_keys().values())


def reset_critic(
    loss: SACLoss, qvalue_network: TensorDictModuleBase, optimizer: torch.optim.Optimizer
) -> None:
    """Give ``loss`` a fresh critic: new Q-networks, their target, no optimiser state.

    After the first feedback round the critic has learned values of the intrinsic
    (state-entropy) reward; PEBBLE starts it afresh on the learned one. The fresh
    parameters are initialised exactly as at construction: ``qvalue_network`` (a
    newly built network of the same shape) goes through ``SACLoss``'s own
    construction, which draws each of the ``num_qvalue_nets`` copies; they replace
    the loss's, in place (the optimiser keeps its references), the target is copied
    from them, and the critic's Adam moments are dropped (B-Pref rebuilds the
    critic's optimiser). The actor and the temperature are left alone.

    Args:
        loss: TorchRL's ``SACLoss`` whose critic is reset.
        qvalue_network: a freshly built Q-network like the one ``loss`` was built with.
        optimizer: the optimiser that steps ``loss``'s parameters.

    Examples:
        >>> import torch
        >>> from tensordict.nn import NormalParamExtractor, TensorDictModule
        >>> from torchrl.modules import MLP, ProbabilisticActor, TanhNormal, ValueOperator
        >>> from torchrl.objectives import SACLoss, SoftUpdate
        >>> def qvalue():
        ...     return ValueOperator(MLP(3, 1, num_cells=[8]), in_keys=["observation", "action"])
        >>> net = torch.nn.Sequential(MLP(2, 2, num_cells=[8]), NormalParamExtractor())
        >>> actor = ProbabilisticActor(
        ...     TensorDictModule(net, ["observation"], ["loc", "scale"]),
        ...     in_keys=["loc", "scale"], distribution_class=TanhNormal)
        >>> loss = SACLoss(actor, qvalue(), delay_qvalue=True)
        >>> target_updater = SoftUpdate(loss, tau=0.005)
        >>> optimizer = torch.optim.Adam(loss.parameters())
        >>> before = loss.qvalue_network_params.clone()
        >>> reset_critic(loss, qvalue(), optimizer)
        >>> (loss.qvalue_network_params != before).any()
        True
        >>> (loss.target_qvalue_network_params == loss.qvalue_network_params).all()
        True
    """
    fresh = SACLoss(
        actor_network=loss.actor_network,
        qvalue_network=qvalue_network,
        num_qvalue_nets=loss.num_qvalue_nets,
        delay_qvalue=loss.delay_qvalue,
    )
    with torch.no_grad():
        loss.qvalue_network_params.update_(fresh.qvalue_network_params.data)
        if loss.delay_qvalue:
            loss.target_qvalue_network_params.update_(loss.qvalue_network_params.data)
    for param in critic_parameters(loss):
        optimizer.state.pop(param, None)
