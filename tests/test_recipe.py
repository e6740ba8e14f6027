"""Smoke tests of recipes/pebble_aug.py: every domain, tiny settings, as a user runs it."""

from __future__ import annotations

import csv
import math
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from torchrl_pref import PreferenceBuffer
from torchrl_pref.envs import DOMAINS

REPO = Path(__file__).resolve().parents[1]
TINY = [
    "collector.total_frames=400",
    "collector.frames_per_batch=100",
    "collector.init_random_frames=100",
    "pebble.unsupervised_frames=100",
    "pebble.segment=10",
    "pebble.feedback_per_round=8",
    "pebble.max_feedback=16",
    "pebble.num_interact=100",
    "pebble.large_batch=2",
    "reward.epochs=1",
    "reward.batch_pairs=8",
    "eval.interval=100000",
    "eval.episodes=1",
    "replay_buffer.batch_size=64",
    "optim.utd_ratio=0.1",
]


def run_recipe(tmp_path: Path, *overrides: str) -> Path:
    run_dir = tmp_path / "run"
    cmd = [sys.executable, str(REPO / "recipes" / "pebble_aug.py"), *TINY, *overrides]
    cmd += [f"run_dir={run_dir}", f"hydra.run.dir={tmp_path / 'hydra'}"]
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=600, cwd=tmp_path)
    assert done.returncode == 0, done.stderr[-3000:]
    return run_dir


def read_scalar(run_dir: Path, name: str) -> list[float]:
    path = run_dir / "logs" / "pebble_aug" / "scalars" / f"{name}.csv"
    with open(path) as f:
        return [float(row[1]) for row in csv.reader(f)]


@pytest.mark.parametrize("domain", DOMAINS)
def test_recipe_runs_each_domain(tmp_path, domain):
    run_dir = run_recipe(tmp_path, f"env.domain={domain}")
    summary = yaml.safe_load((run_dir / "summary.yaml").read_text())
    assert summary["frames"] == 400
    assert summary["asked"] == 16 and summary["labels"] == 16  # two rounds of 8 (oracle)
    assert len(PreferenceBuffer(run_dir / "preferences")) == 16  # labels persisted
    for name in (
        "eval/return_after_pretraining",
        "reward/loss_ce",
        "reward/loss_inv",
        "reward/accuracy",
        "feedback/asked",
        "train/loss_qvalue",
        "time/relabel",
    ):
        values = read_scalar(run_dir, name)
        assert values and all(math.isfinite(v) for v in values), name
    if domain == "sweep_into":
        assert read_scalar(run_dir, "eval/success_after_pretraining")


def test_baseline_through_the_same_path(tmp_path):
    run_dir = run_recipe(tmp_path, "reward.augment=false")
    assert read_scalar(run_dir, "reward/loss_inv") == [0.0, 0.0]
    assert not (
        run_dir / "logs" / "pebble_aug" / "scalars" / "reward" / "accuracy_aug.csv"
    ).exists()


def test_relabel_is_correct_after_the_buffer_wraps():
    sys.path.insert(0, str(REPO / "recipes"))
    import torch
    from omegaconf import OmegaConf
    from pebble_aug import learned_reward, relabel
    from utils import (
        make_environment,
        make_replay_buffer,
        make_reward_model,
        make_trajectory_store,
        segment_steps,
        transitions,
    )

    cfg = OmegaConf.load(REPO / "recipes" / "config" / "pebble_aug.yaml")
    cfg.replay_buffer.size = 100
    env = make_environment(cfg)
    data = env.rollout(150, break_when_any_done=False)
    steps = transitions(data)
    steps["reward"] = torch.zeros_like(steps["true_reward"])
    rb, store = make_replay_buffer(cfg), make_trajectory_store(cfg)
    for part in (slice(0, 80), slice(80, 150)):  # 150 steps in 100 slots: 50 overwritten
        rb.extend(steps[part])
        store.extend(segment_steps(data[part], first_step=part.start))
    ensemble = make_reward_model(cfg, env)
    before = rb.storage.get(torch.arange(100)).clone()
    relabel(rb, store, ensemble)
    after = rb.storage.get(torch.arange(100))
    assert torch.equal(before["observation"], after["observation"])  # only rewards change
    # slot i holds transition i of the last 100 (rolled by the wrap); its reward is the
    # learned reward of that transition's own frame and action
    order = torch.cat([torch.arange(100, 150), torch.arange(50, 100)])
    assert torch.equal(after["observation"], steps["observation"][order])
    expected = learned_reward(ensemble, data["next", "pixels"][order], data["action"][order])
    assert torch.allclose(after["reward"], expected)
    _, stats = relabel(rb, store, ensemble, normalise=True)
    standardised = rb.storage.get(torch.arange(100))["reward"]
    assert stats == pytest.approx((expected.mean().item(), expected.std().item()), rel=1e-4)
    assert torch.allclose(standardised, (expected - stats[0]) / stats[1], atol=1e-5)
    fresh = learned_reward(ensemble, data["next", "pixels"][:5], data["action"][:5], stats)
    raw = learned_reward(ensemble, data["next", "pixels"][:5], data["action"][:5])
    assert torch.allclose(fresh, (raw - stats[0]) / stats[1])  # new steps share the stats
    store.extend(
        segment_steps(data[:3], first_step=150)
    )  # the store runs ahead of the buffer: refused
    with pytest.raises(RuntimeError, match="out of step"):
        relabel(rb, store, ensemble)
    env.close()


def test_checkpoint_and_resume_continue_counters(tmp_path):
    budget = ["pebble.max_feedback=32", "checkpoint.interval=200"]
    run_dir = run_recipe(tmp_path, *budget)
    assert yaml.safe_load((run_dir / "summary.yaml").read_text())["labels"] == 24
    resumed = tmp_path / "again"
    resumed.mkdir()
    cmd = [sys.executable, str(REPO / "recipes" / "pebble_aug.py"), *TINY, *budget]
    cmd += ["collector.total_frames=600", f"resume={run_dir}", f"hydra.run.dir={resumed}"]
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=600, cwd=resumed)
    assert done.returncode == 0, done.stderr[-3000:]
    assert "resumed" in done.stdout and "at frame 400" in done.stdout
    summary = yaml.safe_load((run_dir / "summary.yaml").read_text())
    assert summary["frames"] == 600 and summary["asked"] == 32 and summary["labels"] == 32
    assert len(PreferenceBuffer(run_dir / "preferences")) == 32
    with open(run_dir / "logs/pebble_aug/scalars/feedback/asked.csv") as f:
        steps = [row[0] for row in csv.reader(f)]
    assert steps[-1] == "500"  # the fourth round, after the resume


def test_sigterm_writes_a_checkpoint(tmp_path):
    import signal
    import time

    import torch

    run_dir = tmp_path / "run"
    cmd = [sys.executable, str(REPO / "recipes" / "pebble_aug.py"), *TINY]
    cmd += ["collector.total_frames=100000", "checkpoint.interval=100000", f"run_dir={run_dir}"]
    cmd += [f"hydra.run.dir={tmp_path / 'hydra'}"]
    proc = subprocess.Popen(cmd, cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    deadline = time.time() + 300
    while not (run_dir / "preferences" / "data").exists() and time.time() < deadline:
        time.sleep(0.5)  # wait until the first labels are on disk
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=300)
    assert proc.returncode == 0, err.decode()[-3000:]
    state = torch.load(run_dir / "checkpoint" / "state.pt", weights_only=False)
    assert 200 <= state["loop"]["frames"] < 100000
    assert len(PreferenceBuffer(run_dir / "preferences")) == state["teacher"]["counts"]["labelled"]


@pytest.mark.parametrize(
    "preset, expected",
    [
        ("quadruped_walk", {"pebble.num_interact": 30000, "optim.lr": 1e-4, "reward.epochs": 50}),
        ("sweep_into", {"pebble.max_feedback": 10000, "pebble.feedback_per_round": 50}),
        ("mountaincar", {"pebble.max_feedback": 1000, "pebble.unsupervised_frames": 9000}),
    ],
)
def test_presets_compose(preset, expected):
    from hydra import compose, initialize_config_dir
    from omegaconf import OmegaConf

    with initialize_config_dir(str(REPO / "recipes" / "config"), version_base="1.3"):
        cfg = compose(config_name=preset, overrides=["seed=3"])
    assert cfg.env.domain == preset and cfg.seed == 3
    assert cfg.reward.members == 3 and cfg.pebble.segment == 50  # shared PEBBLE settings
    for key, value in expected.items():
        assert OmegaConf.select(cfg, key) == value, key


def test_demo_preset_composes_with_either_teacher():
    from hydra import compose, initialize_config_dir

    with initialize_config_dir(str(REPO / "recipes" / "config"), version_base="1.3"):
        demo = compose(config_name="demo")
        human = compose(config_name="demo", overrides=["teacher=human"])
    assert demo.env.domain == "mountaincar" and demo.policy.obs == "state"
    assert demo.teacher.kind == "simulated" and demo.pebble.max_feedback <= 300
    assert human.teacher.kind == "human" and human.teacher.host == "127.0.0.1"


def recipe_module(name):
    sys.path.insert(0, str(REPO / "recipes"))
    import importlib

    return importlib.import_module(name)


def pixel_cfg():
    from omegaconf import OmegaConf

    cfg = OmegaConf.load(REPO / "recipes" / "config" / "pebble_aug.yaml")
    cfg.policy.obs, cfg.env.size, cfg.env.grayscale = "pixels", 48, True
    return cfg


def test_pixel_policy_trains_its_encoder_through_the_critic_only():
    import torch

    utils, recipe = recipe_module("utils"), recipe_module("pebble_aug")
    cfg = pixel_cfg()
    env = utils.make_environment(cfg)
    policy, actor, qvalue, encoder = utils.make_sac_agent(cfg, env)
    loss, _ = utils.make_loss_module(cfg, actor, qvalue)
    data = env.rollout(20, policy, break_when_any_done=False)
    assert data["embedding"].shape == (20, cfg.policy.feature_dim)  # the collector's policy
    batch = data.select("pixels", "action", ("next", "pixels"), ("next", "done"))
    batch["next", "terminated"] = data["next", "terminated"]
    batch["next", "reward"] = torch.randn(20, 1)
    loss_actor, loss_qvalue, loss_alpha = recipe.pixel_sac_losses(loss, encoder, batch.clone())
    params = list(encoder.parameters())
    actor_grads = torch.autograd.grad(loss_actor, params, allow_unused=True)
    assert all(g is None for g in actor_grads)  # DrQ: the actor reads detached features
    critic_grads = torch.autograd.grad(loss_qvalue, params, allow_unused=True)
    assert all(g is not None and g.abs().sum() > 0 for g in critic_grads)
    assert loss_alpha.requires_grad and loss_alpha.ndim == 0
    env.close()


def test_pixel_policy_runs_and_checkpoints_its_encoder(tmp_path):
    import torch

    run_dir = run_recipe(tmp_path, "policy.obs=pixels", "env.size=48", "env.grayscale=true")
    summary = yaml.safe_load((run_dir / "summary.yaml").read_text())
    assert summary["frames"] == 400 and summary["labels"] == 16
    assert all(math.isfinite(v) for v in read_scalar(run_dir, "train/loss_qvalue"))
    state = torch.load(run_dir / "checkpoint" / "state.pt", weights_only=False)
    assert any(k.startswith("module.convs") for k in state["encoder"])


def test_seed_steps_hold_their_random_actions():
    import torch
    from omegaconf import OmegaConf

    utils = recipe_module("utils")
    cfg = OmegaConf.load(REPO / "recipes" / "config" / "pebble_aug.yaml")
    cfg.collector.frames_per_batch, cfg.collector.random_action_repeat = 100, 10
    env = utils.make_environment(cfg)
    policy, *_ = utils.make_sac_agent(cfg, env)
    collector = utils.make_collector(cfg, env, policy, total_frames=300, random_frames=200)
    batches = [data.reshape(-1) for data in collector]
    collector.shutdown()
    assert [b.numel() for b in batches] == [100, 100, 100]
    seed = torch.cat([b["action"] for b in batches[:2]]).squeeze(-1)
    changes = (seed[1:] != seed[:-1]).sum().item()
    assert 15 <= changes <= 22  # one new action per 10 steps (and at episode starts)
    policy_actions = batches[2]["action"].squeeze(-1)
    assert (policy_actions[1:] != policy_actions[:-1]).float().mean() > 0.9  # the policy's own
    env.close()


def test_labels_given_while_the_run_was_away_join_the_buffer(tmp_path):
    """A round's answers that never reached the buffer are moved in at the next round."""
    import torch
    from tensordict import TensorDict

    from torchrl_pref import HumanTeacher

    recipe = recipe_module("pebble_aug")
    teacher = HumanTeacher(tmp_path / "human", serve=False)
    pixels = torch.randint(0, 255, (2, 2, 5, 1, 16, 16), dtype=torch.uint8)
    teacher.publish(TensorDict({("segments", "pixels"): pixels}, [2]))
    teacher.db.answer(0, "ada", "left")  # offline, after the run stopped
    buffer = PreferenceBuffer(tmp_path / "prefs", capacity=8)
    assert recipe.recover_labels(teacher, buffer) == 1
    assert buffer[:]["label"].tolist() == [0.0]
    assert recipe.recover_labels(teacher, buffer) == 0  # moved once
    teacher.close()


def _cuda_available() -> bool:
    import torch

    return torch.cuda.is_available()


@pytest.mark.gpu
@pytest.mark.skipif(not _cuda_available(), reason="no CUDA device")
@pytest.mark.parametrize("obs", ["state", "pixels"])
def test_recipe_runs_on_cuda(tmp_path, obs):
    run_dir = run_recipe(tmp_path, "device=cuda", f"policy.obs={obs}", "reward.normalise=true")
    summary = yaml.safe_load((run_dir / "summary.yaml").read_text())
    assert summary["frames"] == 400 and summary["labels"] == 16
    assert all(math.isfinite(v) for v in read_scalar(run_dir, "reward/loss_ce"))
