"""torchrl_pref.objectives.sac: one SAC update on TorchRL's SACLoss."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import NormalParamExtractor, TensorDictModule
from torch import nn
from torchrl.data import Bounded
from torchrl.modules import MLP, ProbabilisticActor, TanhNormal, ValueOperator
from torchrl.objectives import SACLoss, SoftUpdate

from torchrl_pref.objectives import sac_update


@pytest.fixture
def sac():
    torch.manual_seed(0)
    spec = Bounded(-1.0, 1.0, shape=(2,))
    actor = ProbabilisticActor(
        TensorDictModule(
            nn.Sequential(
                MLP(in_features=3, out_features=4, num_cells=[16]), NormalParamExtractor()
            ),
            in_keys=["observation"],
            out_keys=["loc", "scale"],
        ),
        in_keys=["loc", "scale"],
        spec=spec,
        distribution_class=TanhNormal,
    )
    qvalue = ValueOperator(
        MLP(in_features=5, out_features=1, num_cells=[16]), in_keys=["observation", "action"]
    )
    loss = SACLoss(actor, qvalue, action_spec=spec, alpha_init=0.1)
    return loss, torch.optim.Adam(loss.parameters(), lr=1e-2), SoftUpdate(loss, tau=0.5)


def batch(n: int = 32) -> TensorDict:
    return TensorDict(
        {
            "observation": torch.randn(n, 3),
            "action": torch.rand(n, 2) * 2 - 1,
            ("next", "observation"): torch.randn(n, 3),
            ("next", "reward"): torch.ones(n, 1),
            ("next", "done"): torch.zeros(n, 1, dtype=torch.bool),
            ("next", "terminated"): torch.zeros(n, 1, dtype=torch.bool),
        },
        batch_size=[n],
    )


def test_an_update_steps_every_net_and_the_targets_follow_by_tau(sac):
    loss, optimizer, target_updater = sac
    before = {k: v.clone() for k, v in loss.state_dict().items()}
    metrics = sac_update(loss, optimizer, target_updater, batch())
    after = loss.state_dict()
    assert set(metrics) == {"train/loss_qvalue", "train/alpha"}
    assert metrics["train/loss_qvalue"] > 0 and metrics["train/alpha"] > 0
    moved = {k.split(".")[0] for k in before if not torch.equal(before[k], after[k])}
    assert {"actor_network_params", "qvalue_network_params", "log_alpha"} <= moved
    assert "target_qvalue_network_params" in moved
    # the soft update: target <- (1 - tau) target + tau online, with tau 0.5
    for key in before:
        if key.startswith("target_qvalue_network_params"):
            online = after[key.replace("target_", "", 1)]
            expected = 0.5 * before[key] + 0.5 * online
            torch.testing.assert_close(after[key], expected)
