"""The demo as documented (slow: two demo runs, ~10 min on 2 cores; `pytest -m slow`).

What docs/recipe.md says of `make demo` (`--config-name demo`): each run within 5 minutes
alone, its eval right after pre-training reported, the learned reward ranking
flag-reaching segments first on held-out pairs, and, on the CPU model the docs were
measured on, the very final eval that `docs/data/demo_runs.csv` lists for the seed (the
demo runs on one torch thread, as each job of the documented sweep).
"""

from __future__ import annotations

import csv
import subprocess
import sys

import pytest
import yaml

from .test_recipe import REPO, recipe_module

SEEDS = (0, 1)
pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def demo_runs(tmp_path_factory):
    root = tmp_path_factory.mktemp("demo")
    summaries = {}
    for seed in SEEDS:
        run_dir = root / f"seed{seed}"
        cmd = [sys.executable, str(REPO / "recipes" / "pebble_aug.py"), "--config-name", "demo"]
        cmd += [f"seed={seed}", f"run_dir={run_dir}", f"hydra.run.dir={run_dir}/hydra"]
        done = subprocess.run(cmd, capture_output=True, text=True, timeout=900, cwd=root)
        assert done.returncode == 0, done.stderr[-3000:]
        assert "Measured at this scale (docs/results.md" in done.stdout
        summaries[seed] = yaml.safe_load((run_dir / "summary.yaml").read_text())
    return summaries


def documented(seed: int) -> dict:
    with open(REPO / "docs" / "data" / "demo_runs.csv") as f:
        rows = [r for r in csv.DictReader(f) if r["arm"] == "aug_moving" and r["teacher"] == "goal"]
    return next(r for r in rows if int(r["seed"]) == seed)


def test_demo_fits_five_minutes_and_reports_the_pretraining_baseline(demo_runs):
    for summary in demo_runs.values():
        assert summary["wall_s"] <= 300, summary
        assert summary["labels"] == 200 and summary["final_eval_episodes"] == 10
        assert summary["eval_return_after_pretraining"] is not None


def test_demo_reward_ranks_flag_segments_first_on_held_out_pairs(demo_runs):
    for summary in demo_runs.values():
        if summary["reward_heldout_goal_pairs"] >= 5:
            assert summary["reward_heldout_goal_accuracy"] >= 0.7, summary


def test_demo_gives_the_documented_result_on_the_documented_cpu(demo_runs):
    cpu = recipe_module("utils").cpu_model()
    for seed, summary in demo_runs.items():
        row = documented(seed)
        if row["cpu"] != cpu:
            pytest.skip(f"docs measured on {row['cpu']!r}, this is {cpu!r}")
        assert summary["final_eval_return"] == pytest.approx(float(row["final_eval_return"]))
