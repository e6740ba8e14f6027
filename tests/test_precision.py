"""Tests of torchrl_pref.modules.precision and of the precision a RewardEnsemble runs in."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict

from torchrl_pref import MotionMaskAugment, PreferenceLoss, RewardEnsemble
from torchrl_pref.modules import precision as precision_module
from torchrl_pref.modules.precision import measure_precisions, native_bf16, resolve_precision
from torchrl_pref.modules.reward import PixelRewardNet


@pytest.fixture(autouse=True)
def fresh_choices(monkeypatch):
    """Each test resolves ``auto`` afresh (the per-process cache would hide its logic)."""
    monkeypatch.setattr(precision_module, "_CHOICES", {})


def test_explicit_precisions_are_kept():
    assert resolve_precision("float32", "cpu") == "float32"
    assert resolve_precision("bfloat16", "cpu") == "bfloat16"


def test_unknown_precision_is_refused():
    with pytest.raises(ValueError, match="precision='float16'"):
        resolve_precision("float16", "cpu")
    with pytest.raises(ValueError, match="precision"):
        RewardEnsemble((1, 36, 36), precision="half")


def test_auto_is_float32_without_native_bf16(monkeypatch):
    monkeypatch.setattr(precision_module, "native_bf16", lambda device: False)

    def must_not_measure():
        raise AssertionError("no measurement is needed where bf16 is emulated")

    assert resolve_precision("auto", "cpu", measure=must_not_measure) == "float32"


@pytest.mark.parametrize(
    "seconds, expected",
    [
        ({"float32": 1.0, "bfloat16": 0.4}, "bfloat16"),  # AMX-like: bf16 clearly faster
        ({"float32": 1.0, "bfloat16": 0.95}, "float32"),  # a tie goes to the exact one
        ({"float32": 1.0, "bfloat16": 8.0}, "float32"),  # emulated despite the flag
    ],
)
def test_auto_with_native_bf16_takes_the_measured_faster(monkeypatch, seconds, expected):
    monkeypatch.setattr(precision_module, "native_bf16", lambda device: True)
    assert resolve_precision("auto", "cpu", measure=lambda: seconds) == expected


def test_auto_measures_once_per_key(monkeypatch):
    monkeypatch.setattr(precision_module, "native_bf16", lambda device: True)
    calls = []

    def measure():
        calls.append(1)
        return {"float32": 1.0, "bfloat16": 0.5}

    for _ in range(3):
        resolve_precision("auto", "cpu", measure=measure, key=("a",))
    resolve_precision("auto", "cpu", measure=measure, key=("b",))
    assert len(calls) == 2


def test_auto_choice_is_logged(monkeypatch, caplog):
    monkeypatch.setattr(precision_module, "native_bf16", lambda device: False)
    with caplog.at_level("INFO", logger="torchrl_pref.modules.precision"):
        resolve_precision("auto", "cpu")
    assert "chose float32" in caplog.text and "no native bfloat16" in caplog.text


def test_measurement_leaves_the_net_and_random_streams_alone():
    torch.manual_seed(0)
    net = PixelRewardNet((1, 36, 36), action_dim=1)
    before = {k: v.clone() for k, v in net.state_dict().items()}
    state = torch.get_rng_state()
    times = measure_precisions(net, (1, 36, 36), (torch.zeros(4, 1),), batch=4, repeats=1)
    assert set(times) == {"float32", "bfloat16"} and all(t > 0 for t in times.values())
    assert torch.equal(torch.get_rng_state(), state)
    assert all(torch.equal(before[k], v) for k, v in net.state_dict().items())
    assert all(p.grad is None for p in net.parameters())


def test_auto_on_this_cpu_is_never_the_slower():
    """The pick against both precisions measured side by side on this machine."""
    ensemble = RewardEnsemble((1, 48, 48), num_members=1)
    choice = ensemble.compute_precision()
    times = measure_precisions(ensemble.members[0], (1, 48, 48), batch=128, repeats=3)
    other = "bfloat16" if choice == "float32" else "float32"
    if not native_bf16("cpu"):
        assert choice == "float32"
    # a pick may only lose to a margin of noise, never by the emulation's factor
    assert times[choice] <= 1.5 * times[other], (choice, times)


@pytest.mark.parametrize("precision", ["float32", "bfloat16"])
def test_rewards_and_losses_are_float32(precision):
    ensemble = RewardEnsemble((1, 36, 36), action_dim=1, num_members=2, precision=precision)
    gen = torch.Generator().manual_seed(0)
    frames = torch.randint(0, 256, (3, 2, 4, 1, 36, 36), generator=gen, dtype=torch.uint8)
    rewards = ensemble(frames.flatten(0, 2), torch.zeros(24, 1))
    assert rewards.dtype == torch.float32
    pairs = TensorDict(
        segments=TensorDict(pixels=frames, action=torch.zeros(3, 2, 4, 1), batch_size=[3, 2, 4]),
        label=torch.tensor([0.0, 1.0, 1.0]),
        batch_size=[3],
    )
    out = PreferenceLoss(ensemble, augment=MotionMaskAugment(sigmas=(1.0,)))(pairs)
    assert out["loss_ce"].dtype == out["loss_inv"].dtype == torch.float32


def test_bf16_keeps_reward_differences_below_its_rounding():
    """The head runs in float32: two frames a bf16 output would round together stay apart."""
    torch.manual_seed(0)
    ensemble = RewardEnsemble((1, 36, 36), num_members=1, precision="bfloat16")
    frames = torch.full((64, 1, 36, 36), 100, dtype=torch.uint8)
    frames[:, 0, :4] = torch.arange(64, dtype=torch.uint8).view(64, 1, 1)  # a strip differs
    rewards = ensemble(frames)[:, 0]
    # bf16 has 8 bits of mantissa: outputs rounded to it would take few distinct values
    assert rewards.unique().numel() > rewards.to(torch.bfloat16).unique().numel()
