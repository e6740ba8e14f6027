"""The demo preset's bar (slow: three demo runs, ~22 min on 2 cores; `pytest -m slow`).

The bar: each run within 10 minutes, its eval right after pre-training reported, the
learned reward ranking flag-reaching segments first on held-out pairs, and the final
policy reaching the flag (eval return >= 80) in at least 2 of 3 seeds.
"""

from __future__ import annotations

import subprocess
import sys

import pytest
import yaml

from .test_recipe import REPO

SEEDS = (0, 1, 2)
pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def demo_runs(tmp_path_factory):
    root = tmp_path_factory.mktemp("demo")
    summaries = []
    for seed in SEEDS:
        run_dir = root / f"seed{seed}"
        cmd = [sys.executable, str(REPO / "recipes" / "pebble_aug.py"), "--config-name", "demo"]
        cmd += [f"seed={seed}", f"run_dir={run_dir}", f"hydra.run.dir={run_dir}/hydra"]
        done = subprocess.run(cmd, capture_output=True, text=True, timeout=900, cwd=root)
        assert done.returncode == 0, done.stderr[-3000:]
        summaries.append(yaml.safe_load((run_dir / "summary.yaml").read_text()))
    return summaries


def test_demo_fits_ten_minutes_and_reports_the_pretraining_baseline(demo_runs):
    for summary in demo_runs:
        assert summary["wall_s"] <= 600, summary
        assert summary["labels"] == 200
        assert summary["eval_return_after_pretraining"] is not None
        assert summary["final_eval_return"] is not None


def test_demo_reward_ranks_flag_segments_first_on_held_out_pairs(demo_runs):
    for summary in demo_runs:
        assert summary["reward_heldout_goal_pairs"] >= 5, summary
        assert summary["reward_heldout_goal_accuracy"] >= 0.8, summary


def test_demo_policy_reaches_the_flag_in_two_of_three_seeds(demo_runs):
    reached = [s["final_eval_return"] >= 80 for s in demo_runs]
    assert sum(reached) >= 2, [s["final_eval_return"] for s in demo_runs]
