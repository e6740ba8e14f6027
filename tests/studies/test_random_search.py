"""Augmented random search: it improves a linear policy, and its snapshots run in make_env."""

from __future__ import annotations

import json

import pytest
import torch

from torchrl_pref.envs import make_env
from torchrl_pref.studies.behaviours import LinearPolicy
from torchrl_pref.studies.random_search import augmented_random_search, flat_observation


def test_ars_improves_cartpole_and_writes_loadable_snapshots(tmp_path):
    snaps = augmented_random_search(
        "cartpole", "balance", seconds=600, iterations=30, directions=8, top=4, step_size=0.05,
        noise=0.05, episode_steps=200, snapshot_every=0, eval_episodes=2, out_dir=tmp_path,
        log=None,
    )  # fmt: skip
    # zero weights let the pole fall (measured: 135 of 200); 30 iterations balance it longer
    # (measured: 185), a noisy climb: each snapshot scores two fixed initial states
    assert snaps[0].mean_return < 150
    assert [s.iteration for s in snaps] == list(range(31))
    assert snaps[-1].mean_return > snaps[0].mean_return + 30
    table = json.loads((tmp_path / "snapshots.json").read_text())
    assert len(table) == len(snaps)
    last = torch.load(tmp_path / f"snapshot_{len(snaps) - 1}.pt", weights_only=True)
    assert torch.equal(LinearPolicy.from_state_dict(last).weight, snaps[-1].policy.weight)


def test_a_snapshot_reads_the_state_as_make_env_lays_it_out():
    env = make_env("quadruped_walk", seed=0, pixels=False)
    td = env.reset()
    dm = env.base_env._env
    raw = flat_observation(dm.task.get_observation(dm.physics))
    assert torch.allclose(td["observation"].double(), torch.as_tensor(raw), atol=1e-5)
    policy = LinearPolicy(torch.randn(12, raw.shape[0]), torch.zeros(raw.shape[0]), torch.ones(78))
    rollout = env.rollout(5, policy)
    assert rollout["action"].shape == (5, 12) and rollout["action"].abs().max() <= 1
    env.close()


def test_bad_search_settings_are_named():
    with pytest.raises(ValueError, match=r"top must be in \[1, directions=4\]"):
        augmented_random_search(seconds=1, directions=4, top=5, log=None)


def test_the_quadruped_recipe_writes_snapshots_the_study_renders(tmp_path):
    """recipes/quadruped_behaviours.py, then reward_recovery collecting from its snapshots."""
    import subprocess
    import sys

    from tests.recipes.test_pebble_aug import REPO
    from torchrl_pref.studies import EpisodeCache

    ars = tmp_path / "ars"
    cmd = [sys.executable, str(REPO / "recipes" / "quadruped_behaviours.py")]
    cmd += [f"out_dir={ars}", "seconds=4", "snapshot_every=2", "directions=2", "top=1"]
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=300, cwd=tmp_path)
    assert done.returncode == 0, done.stderr[-3000:]
    summary = json.loads((ars / "done.json").read_text())
    assert summary["episodes"] > 0 and summary["cpu"]
    again = subprocess.run(cmd, capture_output=True, text=True, timeout=300, cwd=tmp_path)
    assert "holds a finished search" in again.stdout
    snapshots = len(json.loads((ars / "snapshots.json").read_text()))
    study = [sys.executable, str(REPO / "recipes" / "reward_recovery.py")]
    study += ["domain=quadruped_walk", "size=16", "grayscale=false", "max_steps=20"]
    study += [f"episodes={4 + snapshots}", "collect_only=true", f"ars_dir={ars}"]
    study += [f"cache_dir={tmp_path / 'cache'}", f"out_dir={tmp_path / 'out'}"]
    done = subprocess.run(study, capture_output=True, text=True, timeout=600, cwd=tmp_path)
    assert done.returncode == 0, done.stderr[-3000:]
    (cache_dir,) = (tmp_path / "cache").iterdir()
    cache = EpisodeCache(cache_dir, json.loads((cache_dir / "config.json").read_text()))
    names = [info["behaviour"] for info in cache.infos]
    assert names[:4] == ["random", "held5", "held20", "held50"]
    assert all(n.startswith("ars") for n in names[4:]) and len(names) == 4 + snapshots
    episode = cache[4]
    assert episode["background"].shape == (20, 1, 16, 16) and episode["background"].any()
    assert (tmp_path / "out" / "returns.png").exists()
