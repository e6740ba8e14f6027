"""Tests of torchrl_pref.modules.reward."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict

from torchrl_pref import PixelRewardNet, RewardEnsemble, RewardModel


def frames(*batch, size=48, seed=0):
    gen = torch.Generator().manual_seed(seed)
    return torch.randint(0, 256, (*batch, 3, size, size), generator=gen, dtype=torch.uint8)


class TestRewardEnsemble:
    def test_shapes_and_range(self):
        ens = RewardEnsemble((3, 48, 48), action_dim=2, num_members=4)
        out = ens(frames(5, 7), torch.randn(5, 7, 2))
        assert out.shape == (5, 7, 4) and out.dtype == torch.float32
        assert (out.abs() <= 1).all()  # tanh output
        assert ens.mean(out).shape == ens.std(out).shape == (5, 7)

    def test_uint8_is_scaled(self):
        ens = RewardEnsemble((3, 48, 48), precision="float32")
        x = frames(6)
        assert torch.allclose(ens(x), ens(x.float() / 255), atol=1e-6)

    def test_members_are_independent(self):
        ens = RewardEnsemble((3, 48, 48), num_members=3, precision="float32")
        out = ens(frames(8))
        assert not torch.allclose(out[:, 0], out[:, 1])
        only = ens(frames(8), members=[2])
        assert torch.allclose(only[:, 0], out[:, 2], atol=1e-6)

    def test_action_changes_reward(self):
        ens = RewardEnsemble((3, 48, 48), action_dim=1, precision="float32")
        x = frames(4)
        assert not torch.allclose(ens(x, torch.zeros(4, 1)), ens(x, torch.ones(4, 1)))

    def test_frames_only_option(self):
        ens = RewardEnsemble((3, 48, 48), action_dim=0)
        assert ens(frames(3)).shape == (3, 3)
        assert RewardModel(ens).in_keys == ["pixels"]

    def test_bf16_matches_fp32(self):
        torch.manual_seed(0)
        fp32 = RewardEnsemble((3, 48, 48), action_dim=1, precision="float32")
        bf16 = RewardEnsemble((3, 48, 48), action_dim=1, precision="bfloat16")
        bf16.load_state_dict(fp32.state_dict())
        x, a = frames(16), torch.randn(16, 1)
        assert (fp32(x, a) - bf16(x, a)).abs().max() < 0.05

    def test_channels_last_matches_contiguous(self):
        torch.manual_seed(0)
        nhwc = RewardEnsemble((3, 48, 48), precision="float32", channels_last=True)
        nchw = RewardEnsemble((3, 48, 48), precision="float32", channels_last=False)
        nchw.load_state_dict(nhwc.state_dict())
        x = frames(4)
        assert torch.allclose(nhwc(x), nchw(x), atol=1e-5)

    @pytest.mark.parametrize("encoder", ["nature", "drq"])
    def test_gradients_reach_every_member(self, encoder):
        ens = RewardEnsemble((3, 48, 48), action_dim=1, encoder=encoder)
        ens(frames(4), torch.randn(4, 1)).sum().backward()
        for member in ens.members:
            assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in member.parameters())

    def test_state_dict_roundtrip(self):
        a = RewardEnsemble((3, 48, 48), precision="float32")
        b = RewardEnsemble((3, 48, 48), precision="float32")
        b.load_state_dict(a.state_dict())
        x = frames(3)
        assert torch.equal(a(x), b(x))

    def test_reward_model_face(self):
        ens = RewardEnsemble((3, 48, 48), action_dim=2)
        model = RewardModel(ens, pixels_key=("next", "pixels"), reward_key="r")
        td = TensorDict(
            {("next", "pixels"): frames(2, 5), "action": torch.zeros(2, 5, 2)}, batch_size=[2, 5]
        )
        out = model(td)
        assert out["member_rewards"].shape == (2, 5, 3)
        assert torch.allclose(out["r"], out["member_rewards"].mean(-1, keepdim=True))

    def test_bad_inputs(self):
        ens = RewardEnsemble((3, 48, 48), action_dim=2)
        with pytest.raises(ValueError, match="action"):
            ens(frames(2))
        with pytest.raises(ValueError, match=r"action must have shape \(2, 2\)"):
            ens(frames(2), torch.zeros(2, 3))
        with pytest.raises(ValueError, match=r"\(3, 48, 48\)"):
            ens(frames(2, size=40), torch.zeros(2, 2))
        with pytest.raises(TypeError, match="int64"):
            ens(frames(2).long(), torch.zeros(2, 2))
        with pytest.raises(ValueError, match="too small"):
            PixelRewardNet((3, 20, 20))
        with pytest.raises(ValueError, match="encoder"):
            RewardEnsemble((3, 48, 48), encoder="resnet")
        with pytest.raises(ValueError, match="precision"):
            RewardEnsemble((3, 48, 48), precision="float16")
        with pytest.raises(ValueError, match="action_dim must be >= 0"):
            RewardEnsemble((3, 48, 48), action_dim=-1)
        with pytest.raises(ValueError, match="num_members must be >= 1"):
            RewardEnsemble((3, 48, 48), num_members=0)
        with pytest.raises(ValueError, match=r"\(C, H, W\) of sizes >= 1"):
            RewardEnsemble((3, 0, 48))

    @pytest.mark.parametrize("bad", [float("nan"), float("inf"), -float("inf")])
    def test_non_finite_float_frames_are_refused(self, bad):
        ens = RewardEnsemble((3, 48, 48), num_members=1, precision="float32")
        x = frames(2).float() / 255
        x[1, 0, 5, 5] = bad
        with pytest.raises(ValueError, match="non-finite"):
            ens(x)

    @pytest.mark.parametrize("bad", [float("nan"), float("inf")])
    def test_non_finite_actions_are_refused(self, bad):
        ens = RewardEnsemble((3, 48, 48), action_dim=1, num_members=1, precision="float32")
        action = torch.zeros(2, 1)
        action[1] = bad
        with pytest.raises(ValueError, match="action holds non-finite"):
            ens(frames(2), action)

    @pytest.mark.parametrize("dtype", [torch.float64, torch.float16, torch.bfloat16])
    def test_float_frames_of_any_precision_are_computed_in_float32(self, dtype):
        ens = RewardEnsemble((3, 48, 48), num_members=1, precision="float32")
        x = frames(2).float() / 255
        expected = ens(x)
        got = ens(x.to(dtype))
        assert got.dtype == torch.float32
        tolerance = 1e-5 if dtype == torch.float64 else 5e-2
        assert torch.allclose(got, expected, atol=tolerance)

    @pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")
    def test_cuda(self):
        ens = RewardEnsemble((3, 48, 48), action_dim=1, precision="float32")
        x, a = frames(4), torch.randn(4, 1)
        cpu = ens(x, a)
        gpu = ens.to("cuda")(x.cuda(), a.cuda())
        assert torch.allclose(cpu, gpu.cpu(), atol=1e-4)
