"""recipes/learning_curves.py: curves over seeds from the recipe's evaluations.csv files."""

from __future__ import annotations

import csv
import sys

import numpy as np
import pytest
from scipy import stats

from .test_recipe import REPO


@pytest.fixture
def curves_module():
    sys.path.insert(0, str(REPO / "recipes"))
    import learning_curves

    return learning_curves


def write_run(run_dir, rows):
    run_dir.mkdir(parents=True)
    with open(run_dir / "evaluations.csv", "w") as f:
        f.write("frames,kind,return,success\n")
        for frames, kind, value in rows:
            f.write(f"{frames},{kind},{value},\n")


def test_curves_are_mean_and_t_interval_over_seeds(tmp_path, curves_module):
    arm = curves_module.slug("PEBBLE")
    finals = [90.0, -5.0, 60.0]
    for seed, final in enumerate(finals):
        write_run(
            tmp_path / arm / f"seed{seed}",
            [
                (100, "after_pretraining", -1.0 * seed),
                (200, "periodic", 10.0 + seed),
                (300, "final", final),
            ],
        )
    assert curves_module.main(["--plot-only", "--out", str(tmp_path)]) == 0
    with open(tmp_path / "curves.csv") as f:
        rows = list(csv.DictReader(f))
    final = next(r for r in rows if r["kind"] == "final")
    half = stats.t.ppf(0.975, 2) * np.std(finals, ddof=1) / np.sqrt(3)
    assert float(final["mean"]) == pytest.approx(np.mean(finals))
    assert float(final["ci95"]) == pytest.approx(half)
    assert final["seeds"] == "3" and final["values"] == "90.00 -5.00 60.00"  # every seed kept
    pre = next(r for r in rows if r["kind"] == "after_pretraining")
    assert float(pre["mean"]) == pytest.approx(-1.0) and pre["frames"] == "100"
    assert (tmp_path / "curves.png").stat().st_size > 10_000


def test_plot_only_without_runs_fails_clearly(tmp_path, curves_module, capsys):
    assert curves_module.main(["--plot-only", "--out", str(tmp_path)]) == 1
    assert "no evaluations.csv" in capsys.readouterr().err
