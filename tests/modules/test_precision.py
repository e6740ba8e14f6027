"""Tests of torchrl_pref.modules.precision and of the precision a RewardEnsemble runs in.

Every hardware branch of ``precision="auto"`` runs on every machine: the ``bf16_branch``
fixture forces native bf16 on and off (``TORCHRL_PREF_NATIVE_BF16``), and ``.ci/run``
runs this file again with the machine's own answer flipped.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap

import pytest
import torch
from tensordict import TensorDict

from torchrl_pref import (
    LearnedReward,
    MotionMaskAugment,
    PreferenceLoss,
    RewardEnsemble,
    RewardTrainer,
)
from torchrl_pref.modules import precision as precision_module
from torchrl_pref.modules import reward as reward_module
from torchrl_pref.modules.precision import (
    RESOLVED,
    cache_path,
    measure_precisions,
    native_bf16,
    resolve_precision,
    time_precisions,
)
from torchrl_pref.modules.reward import PixelRewardNet
from torchrl_pref.transforms.perturbations import ColourJitter

FRAME = (1, 36, 36)


def must_not_measure(*args, **kwargs):
    pytest.fail("measured again")


@pytest.fixture(autouse=True)
def fresh_choices(monkeypatch):
    """Each test resolves ``auto`` afresh (the per-process cache would hide its logic)."""
    monkeypatch.setattr(precision_module, "_CHOICES", {})


def pairs(n: int = 6, steps: int = 4, seed: int = 0) -> TensorDict:
    gen = torch.Generator().manual_seed(seed)
    frames = torch.randint(0, 256, (n, 2, steps, *FRAME), generator=gen, dtype=torch.uint8)
    return TensorDict(
        segments=TensorDict(pixels=frames, batch_size=[n, 2, steps]),
        label=torch.randint(0, 2, (n,), generator=gen).float(),
        batch_size=[n],
    )


def trainer_for(ensemble: RewardEnsemble, augment: bool = True) -> RewardTrainer:
    # the jitter draws from torch's global generator: a measurement that moved it would show
    jitter = MotionMaskAugment(sigmas=(1.0,), perturbations={"static": [ColourJitter()]})
    loss = PreferenceLoss(ensemble, augment=jitter if augment else None)
    optimizer = torch.optim.Adam(ensemble.parameters(), lr=1e-3)
    return RewardTrainer(loss, optimizer, batch_pairs=4, max_epochs=2, stop_accuracy=None, seed=0)


def test_explicit_precisions_are_kept():
    assert resolve_precision("float32", "cpu") == "float32"
    assert resolve_precision("bfloat16", "cpu") == "bfloat16"


def test_unknown_precision_is_refused():
    with pytest.raises(ValueError, match="precision='float16'"):
        resolve_precision("float16", "cpu")
    with pytest.raises(ValueError, match="precision"):
        RewardEnsemble(FRAME, precision="half")


def test_the_override_is_read_first_and_checked(monkeypatch):
    monkeypatch.setenv(precision_module.NATIVE_BF16_ENV, "1")
    assert native_bf16("cpu") is True
    monkeypatch.setenv(precision_module.NATIVE_BF16_ENV, "0")
    assert native_bf16("cpu") is False
    monkeypatch.setenv(precision_module.NATIVE_BF16_ENV, "yes")
    with pytest.raises(ValueError, match="TORCHRL_PREF_NATIVE_BF16 must be 0 or 1"):
        native_bf16("cpu")


def test_auto_is_float32_without_native_bf16(monkeypatch):
    monkeypatch.setenv(precision_module.NATIVE_BF16_ENV, "0")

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
    monkeypatch.setenv(precision_module.NATIVE_BF16_ENV, "1")
    assert resolve_precision("auto", "cpu", measure=lambda: seconds) == expected


def test_auto_measures_once_per_key(monkeypatch):
    monkeypatch.setenv(precision_module.NATIVE_BF16_ENV, "1")
    calls = []

    def measure():
        calls.append(1)
        return {"float32": 1.0, "bfloat16": 0.5}

    for _ in range(3):
        resolve_precision("auto", "cpu", measure=measure, key=("a",))
    resolve_precision("auto", "cpu", measure=measure, key=("b",))
    assert len(calls) == 2


def test_the_machine_s_choice_is_read_back_not_measured_again(monkeypatch):
    """A second process (the per-process choices cleared) reads the cache file."""
    monkeypatch.setenv(precision_module.NATIVE_BF16_ENV, "1")
    assert resolve_precision("auto", "cpu", lambda: {"float32": 1.0, "bfloat16": 0.5}) == "bfloat16"
    monkeypatch.setattr(precision_module, "_CHOICES", {})

    def must_not_measure():
        raise AssertionError("this machine has measured this net already")

    assert resolve_precision("auto", "cpu", measure=must_not_measure) == "bfloat16"
    # another machine kind (here: oneDNN limited to AVX2) measures for itself
    monkeypatch.setattr(precision_module, "_CHOICES", {})
    monkeypatch.setenv("ONEDNN_MAX_CPU_ISA", "AVX2")
    assert resolve_precision("auto", "cpu", lambda: {"float32": 1.0, "bfloat16": 3.0}) == "float32"


def test_a_damaged_or_unwritable_cache_measures_again(monkeypatch, tmp_path, caplog):
    monkeypatch.setenv(precision_module.NATIVE_BF16_ENV, "1")
    cache_path().parent.mkdir(parents=True, exist_ok=True)
    cache_path().write_text("{not json")
    assert resolve_precision("auto", "cpu", lambda: {"float32": 1.0, "bfloat16": 0.5}) == "bfloat16"
    assert list(json.loads(cache_path().read_text()).values()) == ["bfloat16"]
    monkeypatch.setattr(precision_module, "_CHOICES", {})
    blocker = tmp_path / "a_file"
    blocker.write_text("")
    monkeypatch.setenv(precision_module.CACHE_ENV, str(blocker / "cache"))  # cannot be made
    with caplog.at_level("WARNING", logger="torchrl_pref.modules.precision"):
        choice = resolve_precision("auto", "cpu", lambda: {"float32": 1.0, "bfloat16": 3.0})
    assert choice == "float32" and "unavailable" in caplog.text


def test_a_cache_file_planted_as_a_link_is_not_written_through(monkeypatch, tmp_path):
    monkeypatch.setenv(precision_module.NATIVE_BF16_ENV, "1")
    target = tmp_path / "elsewhere.json"
    target.write_text("{}")
    cache_path().parent.mkdir(parents=True, exist_ok=True)
    cache_path().symlink_to(target)
    resolve_precision("auto", "cpu", lambda: {"float32": 1.0, "bfloat16": 0.5})
    assert target.read_text() == "{}" and not cache_path().is_symlink()


def test_auto_choice_is_logged(monkeypatch, caplog):
    monkeypatch.setenv(precision_module.NATIVE_BF16_ENV, "0")
    with caplog.at_level("INFO", logger="torchrl_pref.modules.precision"):
        resolve_precision("auto", "cpu")
    assert "chose float32" in caplog.text and "no native bfloat16" in caplog.text


@pytest.mark.parametrize("mode", ["no_grad", "inference_mode"])
def test_measurement_leaves_the_net_and_the_caller_alone(mode):
    torch.manual_seed(0)
    net = PixelRewardNet(FRAME, action_dim=1)
    before = {k: v.clone() for k, v in net.state_dict().items()}
    state, threads = torch.get_rng_state(), torch.get_num_threads()
    context = torch.no_grad() if mode == "no_grad" else torch.inference_mode()
    with context:
        times = measure_precisions(net, FRAME, (torch.zeros(4, 1),), batch=4, repeats=1)
        assert not torch.is_grad_enabled()
    assert set(times) == {"float32", "bfloat16"} and all(t > 0 for t in times.values())
    assert torch.equal(torch.get_rng_state(), state) and torch.get_num_threads() == threads
    assert all(torch.equal(before[k], v) for k, v in net.state_dict().items())
    assert all(p.grad is None for p in net.parameters())


def test_time_precisions_interleaves_the_two():
    calls = []
    time_precisions(calls.append, repeats=2)
    # one untimed each, then rounds that alternate which precision goes first
    assert calls == ["float32", "bfloat16", "float32", "bfloat16", "bfloat16", "float32"]


@pytest.mark.parametrize("mode", ["no_grad", "inference_mode"])
def test_a_first_forward_under_no_grad_resolves_auto(bf16_branch, mode):
    """The bug of issue 33: the native-bf16 branch measured with a backward under no_grad."""
    torch.manual_seed(0)
    ensemble = RewardEnsemble(FRAME, action_dim=1, num_members=2, feature_dim=32, hidden_dim=16)
    frames = torch.randint(0, 256, (5, *FRAME), dtype=torch.uint8)
    context = torch.no_grad() if mode == "no_grad" else torch.inference_mode()
    with context:
        rewards = ensemble(frames, torch.zeros(5, 1))
    assert rewards.shape == (5, 2) and torch.isfinite(rewards).all()
    expected = ("float32",) if bf16_branch == "no_native_bf16" else ("float32", "bfloat16")
    assert ensemble.resolved_precision() in expected


def test_an_ensemble_keeps_its_precision_whatever_the_threads(monkeypatch):
    """One precision per run: the old per-(threads) key re-measured a resumed run's relabel."""
    monkeypatch.setenv(precision_module.NATIVE_BF16_ENV, "1")
    ensemble = RewardEnsemble(FRAME, num_members=1, feature_dim=32, hidden_dim=16)
    ensemble.resolve_precision(lambda: {"float32": 1.0, "bfloat16": 0.5})
    before = torch.get_num_threads()
    monkeypatch.setattr(precision_module, "_CHOICES", {})
    monkeypatch.setattr(reward_module, "measure_precisions", must_not_measure)
    try:
        torch.set_num_threads(1 if before > 1 else 2)
        with torch.no_grad():
            ensemble(torch.zeros(3, *FRAME, dtype=torch.uint8))
    finally:
        torch.set_num_threads(before)
    assert ensemble.resolved_precision() == "bfloat16"


def test_set_precision_is_checked():
    with pytest.raises(ValueError, match="one of"):
        RewardEnsemble(FRAME).set_precision("auto")
    with pytest.raises(ValueError, match="built with precision='float32'"):
        RewardEnsemble(FRAME, precision="float32").set_precision("bfloat16")


def test_the_trainer_measures_its_own_step_and_changes_nothing_else(bf16_branch):
    """Training with ``auto`` (measured) gives bit for bit the weights of training with the
    precision it chose given explicitly: the measurement moved no weight, no optimiser
    state and no random stream."""
    torch.manual_seed(0)
    auto = RewardEnsemble(FRAME, num_members=2, feature_dim=32, hidden_dim=16)
    explicit = RewardEnsemble(FRAME, num_members=2, feature_dim=32, hidden_dim=16)
    explicit.load_state_dict(auto.state_dict())
    data = pairs()
    torch.manual_seed(1)
    trainer_for(auto).train(data)
    chosen = auto.resolved_precision()
    assert chosen in (("float32",) if bf16_branch == "no_native_bf16" else RESOLVED)
    explicit.set_precision(chosen)
    torch.manual_seed(1)
    trainer_for(explicit).train(data)
    for (name, a), b in zip(auto.state_dict().items(), explicit.state_dict().values(), strict=True):
        assert torch.equal(a, b), name


def test_the_trainer_s_measurement_times_the_loss_it_trains(monkeypatch):
    monkeypatch.setenv(precision_module.NATIVE_BF16_ENV, "1")
    ensemble = RewardEnsemble(FRAME, num_members=2, feature_dim=32, hidden_dim=16)
    trainer = trainer_for(ensemble)
    seen = []
    forward = trainer.loss.forward

    def spy(batch):
        seen.append((ensemble.compute_precision(), tuple(batch.batch_size)))
        return forward(batch)

    monkeypatch.setattr(trainer.loss, "forward", spy)
    seconds = trainer.measure_precisions(pairs(12))
    assert set(seconds) == set(RESOLVED)
    # per member, the trainer's batch (capped at MEASURE_PAIRS), in each precision in turn
    f32, bf16 = ("float32", (2, 4)), ("bfloat16", (2, 4))
    assert seen == [f32, bf16, f32, bf16, bf16, f32, f32, bf16]
    assert ensemble.resolved_precision() is None  # measuring decides nothing by itself


def test_a_saved_model_loads_in_the_precision_it_was_trained_in(tmp_path, monkeypatch):
    monkeypatch.setenv(precision_module.NATIVE_BF16_ENV, "1")
    ensemble = RewardEnsemble(FRAME, num_members=1, feature_dim=32, hidden_dim=16)
    ensemble.set_precision("bfloat16")
    ensemble.save(tmp_path / "model")
    monkeypatch.setattr(reward_module, "measure_precisions", must_not_measure)
    assert RewardEnsemble.load(tmp_path / "model").resolved_precision() == "bfloat16"
    reward = LearnedReward.load(tmp_path / "model")
    assert reward.ensemble.resolved_precision() == "bfloat16"
    forced = LearnedReward.load(tmp_path / "model", precision="float32")
    assert forced.ensemble.compute_precision() == "float32"
    monkeypatch.setenv(precision_module.NATIVE_BF16_ENV, "0")  # loaded where bf16 is emulated
    with pytest.warns(UserWarning, match="emulates"):
        RewardEnsemble.load(tmp_path / "model")


def test_processes_of_one_machine_agree(tmp_path):
    """Three fresh processes at once, one machine cache: one measures, the others read it."""
    script = textwrap.dedent(
        """
        import torch
        from torchrl_pref import RewardEnsemble
        ensemble = RewardEnsemble((1, 36, 36), num_members=1, feature_dim=32, hidden_dim=16)
        with torch.no_grad():
            ensemble(torch.zeros(2, 1, 36, 36, dtype=torch.uint8))
        print(ensemble.resolved_precision())
        """
    )
    env = {**os.environ, precision_module.NATIVE_BF16_ENV: "1"}
    # started together: they meet at the cache's lock, one measures, the others read
    processes = [
        subprocess.Popen([sys.executable, "-c", script], env=env, stdout=subprocess.PIPE, text=True)
        for _ in range(3)
    ]
    choices = [p.communicate(timeout=300)[0].strip() for p in processes]
    assert all(p.returncode == 0 for p in processes)
    assert len(json.loads(cache_path().read_text())) == 1  # one measurement, one entry
    assert len(set(choices)) == 1 and choices[0] in RESOLVED, choices
    assert cache_path().exists()


@pytest.mark.parametrize("precision", ["float32", "bfloat16"])
def test_rewards_and_losses_are_float32(precision):
    ensemble = RewardEnsemble(FRAME, action_dim=1, num_members=2, precision=precision)
    gen = torch.Generator().manual_seed(0)
    frames = torch.randint(0, 256, (3, 2, 4, *FRAME), generator=gen, dtype=torch.uint8)
    rewards = ensemble(frames.flatten(0, 2), torch.zeros(24, 1))
    assert rewards.dtype == torch.float32
    data = TensorDict(
        segments=TensorDict(pixels=frames, action=torch.zeros(3, 2, 4, 1), batch_size=[3, 2, 4]),
        label=torch.tensor([0.0, 1.0, 1.0]),
        batch_size=[3],
    )
    out = PreferenceLoss(ensemble, augment=MotionMaskAugment(sigmas=(1.0,)))(data)
    assert out["loss_ce"].dtype == out["loss_inv"].dtype == torch.float32


def test_bf16_keeps_reward_differences_below_its_rounding():
    """The head runs in float32: two frames a bf16 output would round together stay apart."""
    torch.manual_seed(0)
    ensemble = RewardEnsemble(FRAME, num_members=1, precision="bfloat16")
    frames = torch.full((64, *FRAME), 100, dtype=torch.uint8)
    frames[:, 0, :4] = torch.arange(64, dtype=torch.uint8).view(64, 1, 1)  # a strip differs
    rewards = ensemble(frames)[:, 0]
    # bf16 has 8 bits of mantissa: outputs rounded to it would take few distinct values
    assert rewards.unique().numel() > rewards.to(torch.bfloat16).unique().numel()


def test_a_frozen_auto_ensemble_resolves_under_no_grad(bf16_branch):
    """A shipped reward is frozen (requires_grad=False): its first forward still measures."""
    ensemble = RewardEnsemble(FRAME, num_members=1, feature_dim=32, hidden_dim=16)
    ensemble.requires_grad_(False)
    with torch.no_grad():
        rewards = ensemble(torch.zeros(2, *FRAME, dtype=torch.uint8))
    assert torch.isfinite(rewards).all() and ensemble.resolved_precision() in RESOLVED
    assert not any(p.requires_grad for p in ensemble.parameters())


def test_nets_of_other_sizes_never_share_a_choice(monkeypatch):
    monkeypatch.setenv(precision_module.NATIVE_BF16_ENV, "1")
    calls = []

    def measure(name, seconds):
        return lambda: calls.append(name) or seconds

    big = RewardEnsemble(FRAME, num_members=1, feature_dim=32, hidden_dim=16)
    small = RewardEnsemble(FRAME, num_members=2, feature_dim=8, hidden_dim=4, dedupe=False)
    assert big.resolve_precision(measure("big", {"float32": 1.0, "bfloat16": 0.5})) == "bfloat16"
    assert small.resolve_precision(measure("small", {"float32": 1.0, "bfloat16": 3.0})) == "float32"
    assert calls == ["big", "small"]


def test_one_device_has_one_name():
    ensemble = RewardEnsemble(FRAME, num_members=1, feature_dim=32, hidden_dim=16)
    ensemble.set_precision("bfloat16", device="cpu:0")
    assert ensemble.resolved_precision() == ensemble.resolved_precision("cpu") == "bfloat16"


def test_a_cache_that_cannot_be_written_costs_a_measurement_not_the_run(monkeypatch, caplog):
    monkeypatch.setenv(precision_module.NATIVE_BF16_ENV, "1")
    cache_path().mkdir(parents=True)  # a directory where the file goes
    with caplog.at_level("WARNING", logger="torchrl_pref.modules.precision"):
        assert resolve_precision("auto", "cpu", lambda: {"float32": 1.0, "bfloat16": 0.5}) == (
            "bfloat16"
        )
    assert "not written" in caplog.text
    assert not [p for p in cache_path().parent.iterdir() if p.name.endswith(".tmp")]


def test_a_cache_planted_as_a_link_is_not_read(monkeypatch, tmp_path):
    monkeypatch.setenv(precision_module.NATIVE_BF16_ENV, "1")
    planted = tmp_path / "planted.json"
    resolve_precision("auto", "cpu", lambda: {"float32": 1.0, "bfloat16": 0.5}, key=("k",))
    planted.write_text(cache_path().read_text().replace("bfloat16", "float32"))
    cache_path().unlink()
    cache_path().symlink_to(planted)
    monkeypatch.setattr(precision_module, "_CHOICES", {})
    calls = []
    choice = resolve_precision(
        "auto", "cpu", lambda: calls.append(1) or {"float32": 1.0, "bfloat16": 0.5}, key=("k",)
    )
    assert choice == "bfloat16" and calls == [1]  # measured: the planted file was not read
