"""Behaviour policies: noise-free controllers solve their task; noise spreads the returns."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict

from torchrl_pref.envs import make_env
from torchrl_pref.studies.behaviours import EnergyPolicy, MetaWorldScriptedPolicy


def test_the_energy_pump_reaches_the_flag_and_noise_makes_it_slower():
    env = make_env("mountaincar", seed=0, pixels=False)
    steps = {}
    for noise in (0.0, 1.5):
        policy = EnergyPolicy(noise, torch.Generator().manual_seed(0))
        rollout = env.rollout(999, policy)
        assert rollout["next", "terminated"].any(), noise  # the flag
        steps[noise] = rollout.numel()
        assert rollout["action"].abs().max() <= 1.0
    assert steps[0.0] < steps[1.5]
    env.close()


def test_the_sweep_into_expert_succeeds_and_its_noise_is_seeded():
    env = make_env("sweep_into", seed=0, pixels=False)
    rollout = env.rollout(500, MetaWorldScriptedPolicy("sweep-into-v3", 0.0))
    assert (rollout["next", "success"] > 0).any()
    td = TensorDict(observation=rollout["observation"][:5], batch_size=[5])
    a = MetaWorldScriptedPolicy("sweep-into-v3", 1.0, torch.Generator().manual_seed(3))(td.clone())
    b = MetaWorldScriptedPolicy("sweep-into-v3", 1.0, torch.Generator().manual_seed(3))(td.clone())
    clean = MetaWorldScriptedPolicy("sweep-into-v3", 0.0)(td.clone())
    assert torch.equal(a["action"], b["action"]) and not torch.equal(a["action"], clean["action"])
    assert a["action"].shape == (5, 4)
    env.close()


def test_refusals_name_the_task_or_the_noise():
    with pytest.raises(ValueError, match="no scripted policy for 'fly-v3'"):
        MetaWorldScriptedPolicy("fly-v3", 0.0)
    with pytest.raises(ValueError, match="noise must be >= 0"):
        EnergyPolicy(-1.0)


def test_the_linear_policy_normalises_clips_and_round_trips_through_weights_only(tmp_path):
    from torchrl_pref.studies.behaviours import LinearPolicy

    policy = LinearPolicy(
        torch.tensor([[1.0, 0.0], [0.0, -3.0]]), mean=[1.0, 0.0], std=[2.0, 1.0], low=-1, high=1
    )
    td = TensorDict(observation=torch.tensor([[3.0, 0.1], [1.0, -2.0]]), batch_size=[2])
    action = policy(td)["action"]
    assert torch.allclose(action, torch.tensor([[1.0, -0.3], [0.0, 1.0]]))  # 6.0 clipped to 1
    assert action.dtype == torch.float32
    torch.save(policy.state_dict(), tmp_path / "p.pt")
    again = LinearPolicy.from_state_dict(torch.load(tmp_path / "p.pt", weights_only=True))
    assert torch.equal(again(td.clone())["action"], action)
    with pytest.raises(ValueError, match=r"mean and std must be \[2\]"):
        LinearPolicy(torch.zeros(1, 2), mean=[0.0], std=[1.0, 1.0])
