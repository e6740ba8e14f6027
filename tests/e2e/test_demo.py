"""The demo as documented (slow: two demo runs, ~10 min on 2 cores; `pytest -m slow`).

What docs/recipe.md says of `make demo` (`--config-name demo`): 200 labels, its eval right
after pre-training reported, the learned reward ranking flag-reaching segments first on
held-out pairs, and, on a CPU model a documented sweep ran on, the very final eval that
sweep lists for the seed. The runs here take the sweep's one thread for the reward nets
(`reward.threads=1`; `make demo` alone gives them two, which may sum floats in another order:
on the AMD EPYC (AVX2) of the documented sweep both gave seed 0's final eval bit for bit).
Its time is a benchmark's matter (docs/recipe.md gives it per CPU kind), not a test's.
"""

from __future__ import annotations

import csv
import subprocess
import sys

import pytest
import torch
import yaml

from tests.recipes.test_pebble_aug import REPO
from torchrl_pref.modules.precision import cpu_model

SEEDS = (0, 1)
pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def demo_runs(tmp_path_factory):
    root = tmp_path_factory.mktemp("demo")
    summaries = {}
    for seed in SEEDS:
        run_dir = root / f"seed{seed}"
        cmd = [sys.executable, str(REPO / "recipes" / "pebble_aug.py"), "--config-name", "demo"]
        cmd += [f"seed={seed}", "reward.threads=1", f"run_dir={run_dir}"]
        cmd += [f"hydra.run.dir={run_dir}/hydra"]
        done = subprocess.run(cmd, capture_output=True, text=True, timeout=900, cwd=root)
        assert done.returncode == 0, done.stderr[-3000:]
        assert "Measured at this scale (docs/results.md" in done.stdout
        summaries[seed] = yaml.safe_load((run_dir / "summary.yaml").read_text())
    return summaries


#: The documented sweeps of the demo, newest first (each names the CPU it ran on).
SWEEPS = ("demo_avx2_runs.csv", "demo_runs.csv")


def documented(seed: int, cpu: str) -> dict | None:
    """The documented run of ``seed`` on this CPU kind (model and kernel level), if any."""
    capability = torch.backends.cpu.get_cpu_capability()
    for name in SWEEPS:
        with open(REPO / "docs" / "data" / name) as f:
            for row in csv.DictReader(f):
                mine = row["arm"] == "aug_moving" and row["teacher"] == "goal"
                same_cpu = row["cpu"] == cpu and row.get("cpu_capability") in (None, capability)
                if mine and int(row["seed"]) == seed and same_cpu:
                    return row
    return None


def test_demo_asks_its_labels_and_reports_the_pretraining_baseline(demo_runs):
    for summary in demo_runs.values():
        assert summary["labels"] == 200 and summary["final_eval_episodes"] == 10
        assert summary["eval_return_after_pretraining"] is not None


def test_demo_reward_ranks_flag_segments_first_on_held_out_pairs(demo_runs):
    for summary in demo_runs.values():
        if summary["reward_heldout_goal_pairs"] >= 5:
            assert summary["reward_heldout_goal_accuracy"] >= 0.7, summary


def test_demo_gives_the_documented_result_on_the_documented_cpu(demo_runs):
    cpu = cpu_model()
    for seed, summary in demo_runs.items():
        row = documented(seed, cpu)
        if row is None:
            pytest.skip(f"no documented sweep ran on {cpu!r}")
        assert summary["final_eval_return"] == pytest.approx(float(row["final_eval_return"]))
