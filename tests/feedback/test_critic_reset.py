"""PEBBLE's critic reset on TorchRL's SACLoss (torchrl_pref.feedback.critic_reset)."""

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import NormalParamExtractor, TensorDictModule
from torchrl.data import Bounded
from torchrl.modules import MLP, ProbabilisticActor, TanhNormal, ValueOperator
from torchrl.objectives import SACLoss, SoftUpdate, group_optimizers

from torchrl_pref.feedback import critic_parameters, reset_critic


def qvalue_network():
    return ValueOperator(MLP(3, 1, num_cells=[16, 16]), in_keys=["observation", "action"])


def make_loss(num_qvalue_nets: int = 2, delay_qvalue: bool = True):
    torch.manual_seed(0)
    net = torch.nn.Sequential(MLP(2, 2, num_cells=[16]), NormalParamExtractor())
    actor = ProbabilisticActor(
        TensorDictModule(net, ["observation"], ["loc", "scale"]),
        in_keys=["loc", "scale"],
        spec=Bounded(-1.0, 1.0, (1,)),
        distribution_class=TanhNormal,
    )
    loss = SACLoss(
        actor, qvalue_network(), num_qvalue_nets=num_qvalue_nets, delay_qvalue=delay_qvalue
    )
    loss.make_value_estimator(gamma=0.99)
    if delay_qvalue:
        SoftUpdate(loss, tau=0.005)
    optimizer = group_optimizers(
        torch.optim.Adam(loss.actor_network_params.flatten_keys().values()),
        torch.optim.Adam(critic_parameters(loss)),
        torch.optim.Adam([loss.log_alpha]),
    )
    return loss, optimizer


def train_once(loss, optimizer) -> None:
    batch = TensorDict(
        {
            "observation": torch.randn(32, 2),
            "action": torch.rand(32, 1) * 2 - 1,
            ("next", "observation"): torch.randn(32, 2),
            ("next", "reward"): torch.randn(32, 1),
            ("next", "done"): torch.zeros(32, 1, dtype=torch.bool),
            ("next", "terminated"): torch.zeros(32, 1, dtype=torch.bool),
        },
        batch_size=[32],
    )
    out = loss(batch)
    optimizer.zero_grad()
    (out["loss_actor"] + out["loss_qvalue"] + out["loss_alpha"]).backward()
    optimizer.step()


@pytest.mark.parametrize("num_qvalue_nets", [1, 2, 3])
def test_the_reset_is_a_fresh_construction_and_drops_the_critic_moments(num_qvalue_nets):
    loss, optimizer = make_loss(num_qvalue_nets)
    train_once(loss, optimizer)
    actor_before = loss.actor_network_params.clone()
    alpha_before = loss.log_alpha.detach().clone()
    critic_before = loss.qvalue_network_params.clone()
    torch.manual_seed(7)
    reset_critic(loss, qvalue_network(), optimizer)
    torch.manual_seed(7)  # the same draws build the critic the reset must equal
    fresh = SACLoss(loss.actor_network, qvalue_network(), num_qvalue_nets=num_qvalue_nets)
    assert (loss.qvalue_network_params == fresh.qvalue_network_params).all()
    assert (loss.qvalue_network_params != critic_before).any()
    assert (loss.target_qvalue_network_params == loss.qvalue_network_params).all()
    biases = [v for k, v in loss.qvalue_network_params.items(True, True) if k[-1] == "bias"]
    assert all(b.abs().sum() > 0 for b in biases)  # initialised, not zeroed
    if num_qvalue_nets > 1:  # each copy drawn apart, as SACLoss draws them
        weight = next(
            v for k, v in loss.qvalue_network_params.items(True, True) if k[-1] == "weight"
        )
        assert not torch.equal(weight[0], weight[1])
    critic = set(map(id, critic_parameters(loss)))
    assert not any(id(p) in critic for p in optimizer.state)  # no stale Adam moments
    assert len(optimizer.state) > 0  # the actor's and the temperature's remain
    assert (loss.actor_network_params == actor_before).all()
    assert torch.equal(loss.log_alpha.detach(), alpha_before)


def test_training_goes_on_after_the_reset_with_the_same_parameter_objects():
    """The optimiser keeps stepping the loss's parameters: they are updated in place."""
    loss, optimizer = make_loss()
    ids = [id(p) for p in critic_parameters(loss)]
    train_once(loss, optimizer)
    reset_critic(loss, qvalue_network(), optimizer)
    after_reset = loss.qvalue_network_params.clone()
    assert [id(p) for p in critic_parameters(loss)] == ids
    train_once(loss, optimizer)
    assert (loss.qvalue_network_params != after_reset).any()  # the fresh critic learns
