"""recipes/learning_curves.py: a sweep's runs aggregated with rliable."""

from __future__ import annotations

import csv
import sys

import numpy as np
import pytest
import yaml
from scipy import stats

from tests.recipes.test_pebble_aug import REPO


@pytest.fixture
def curves_module():
    sys.path.insert(0, str(REPO / "recipes"))
    import learning_curves

    return learning_curves


def write_run(root, group, seed, final, periodic, finished=True):
    run_dir = root / group / f"seed{seed}"
    run_dir.mkdir(parents=True)
    with open(run_dir / "evaluations.csv", "w") as f:
        f.write("frames,kind,return,success\n")
        f.write(f"6000,after_pretraining,{-seed},\n")
        for frames, value in periodic:
            f.write(f"{frames},periodic,{value},\n")
        if finished:
            f.write(f"20000,final,{final},\n")
    summary = {
        "frames": 20000,
        "final_eval_return": final if finished else None,
        "final_eval_success": float(final > 80),
        "eval_return_after_pretraining": -seed,
        "reward_heldout_accuracy": 0.8,
        "reward_heldout_goal_accuracy": 1.0,
        "labels": 200,
        "equal_labels": 150 + seed,
        "wall_s": 300.0 + seed,
        "cpu": "Test CPU",
    }
    (run_dir / "summary.yaml").write_text(yaml.safe_dump(summary))


AUG = [93.0, 91.0, -40.0, 88.0, 95.0, 90.0]
PEBBLE = [-50.0, 85.0, -30.0, -90.0, 80.0, 10.0]


@pytest.fixture
def sweep(tmp_path):
    for seed, final in enumerate(AUG):
        write_run(tmp_path, "aug_moving_goal", seed, final, [(2000, seed), (4000, final)])
    for seed, final in enumerate(PEBBLE):
        write_run(tmp_path, "pebble_goal", seed, final, [(2000, -seed), (4000, final)])
    write_run(tmp_path, "pebble_goal", 100, 1000.0, [(2000, 0.0)])  # a tuning seed
    write_run(tmp_path, "pebble_goal", 7, 0.0, [(2000, 0.0)], finished=False)  # stopped
    write_run(tmp_path, "sac_true_goal", 0, 92.0, [(2000, 50.0)])
    return tmp_path


def test_every_finished_reported_run_is_a_row_and_tuning_seeds_are_left_out(sweep, curves_module):
    data, img = sweep / "data", sweep / "img"
    assert (
        curves_module.main([str(sweep), "--data", str(data), "--img", str(img), "--reps", "200"])
        == 0
    )
    with open(data / "demo_runs.csv") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == len(AUG) + len(PEBBLE) + 1  # not seed 100, not the stopped seed 7
    assert tuple(rows[0]) == curves_module.RUN_COLUMNS
    assert {(r["arm"], r["teacher"]) for r in rows} == {
        ("aug_moving", "goal"),
        ("pebble", "goal"),
        ("sac_true", "none"),
    }
    assert all(r["cpu"] == "Test CPU" for r in rows)
    assert (img / "demo_curves.png").stat().st_size > 10_000
    assert (img / "demo_profile.png").stat().st_size > 10_000
    aggregates = (data / "demo_aggregates.csv").read_text()
    (data / "demo_aggregates.csv").unlink()
    (img / "demo_curves.png").unlink()
    # again from the collected CSVs alone (the sweep's directories are not committed)
    assert curves_module.main(["--data", str(data), "--img", str(img), "--reps", "200"]) == 0
    assert (data / "demo_aggregates.csv").read_text() == aggregates
    assert (img / "demo_curves.png").exists()


def test_aggregates_are_rliable_iqm_with_intervals(sweep, curves_module):
    data = sweep / "data"
    curves_module.main(
        [str(sweep), "--data", str(data), "--img", str(sweep / "img"), "--reps", "1000"]
    )
    with open(data / "demo_aggregates.csv") as f:
        aggregates = {r["group"]: r for r in csv.DictReader(f)}
    aug = aggregates["aug_moving/goal"]
    assert float(aug["final_iqm"]) == pytest.approx(stats.trim_mean(AUG, 0.25))
    assert float(aug["final_low"]) <= float(aug["final_iqm"]) <= float(aug["final_high"])
    assert aug["runs"] == "6" and aug["runs_at_80_or_more"] == "5"
    # P(X > Y) over all pairs of runs, ties counting half
    wins = np.mean([[float(x > y) + 0.5 * float(x == y) for y in PEBBLE] for x in AUG])
    p, interval = aug["p_improvement_over_pebble_goal"].split(" ", 1)
    assert float(p) == pytest.approx(wins, abs=1e-3)
    low, high = (float(v) for v in interval.strip("[]").split(","))
    assert low - 1e-3 <= wins <= high + 1e-3
    with open(data / "demo_curves.csv") as f:
        curve = [r for r in csv.DictReader(f) if r["group"] == "pebble/goal"]
    assert [int(r["frames"]) for r in curve] == [2000, 4000]
    assert float(curve[1]["iqm"]) == pytest.approx(stats.trim_mean(PEBBLE, 0.25))


@pytest.mark.slow  # ~1.5 min: the study report end to end (study tooling, opt-in)
def test_the_results_tables_are_written_from_the_same_runs(sweep, curves_module):
    data = sweep / "data"
    curves_module.main([str(sweep), "--data", str(data), "--img", str(sweep / "img")])
    tables = (data / "demo_tables.md").read_text().splitlines()
    aggregate = next(line for line in tables if line.startswith("| PEBBLE + augmentation (moving)"))
    cells = [c.strip() for c in aggregate.strip("|").split("|")]
    assert cells[1:3] == ["goal", "6"]
    assert cells[3] == f"{stats.trim_mean(AUG, 0.25):.1f}" + cells[3][cells[3].index(" ") :]
    assert cells[5] == "5 of 6" and cells[6] == "83%"  # 5 of 6 runs had success 1.0
    assert cells[8].startswith("0.") and cells[8].endswith("] over pebble_goal")  # P(> PEBBLE)
    per_run = [line for line in tables if line.count("|") == 12 and "Test CPU" in line]
    assert len(per_run) == len(AUG) + len(PEBBLE) + 1
    assert "| 153 of 200 |" in next(line for line in per_run if "| goal | 3 |" in line)


def test_no_runs_fails_clearly(tmp_path, curves_module, capsys):
    assert curves_module.main([str(tmp_path)]) == 1
    assert "no finished run" in capsys.readouterr().err
    assert curves_module.main(["--data", str(tmp_path / "none")]) == 1
    assert "collect a sweep first" in capsys.readouterr().err


def test_runs_whose_summary_lacks_the_ties_read_them_from_the_logs(tmp_path, curves_module):
    scalars = tmp_path / "logs" / "demo_study" / "scalars" / "feedback"
    scalars.mkdir(parents=True)
    (scalars / "equal.csv").write_text("6000,40.0\n8000,93.0\n")
    assert curves_module.last_logged(tmp_path, "feedback/equal") == 93.0
    assert curves_module.last_logged(tmp_path, "feedback/asked") is None


def write_floor(path, episodes: dict[str, list[float]]) -> None:
    rows = [
        {"domain": domain, "episode": i, "return": value}
        for domain, returns in episodes.items()
        for i, value in enumerate(returns)
    ]
    with open(path, "w", newline="") as f:
        writer = csv.DictWriter(f, ["domain", "episode", "return"])
        writer.writeheader()
        writer.writerows(rows)


#: A bimodal random policy: most episodes near 0, a few at 500 (quadruped-walk's upright starts).
FLOOR = [0.0] * 8 + [500.0] * 2 + [10.0] * 10 + [0.0] * 9 + [200.0] + [7.0] * 4


def test_the_random_floor_is_an_arm_of_ten_episode_means_compared_with_every_arm(
    sweep, curves_module, tmp_path
):
    """The floor's runs are means of 10 episodes, as a run's final eval is: 100, 10 and 20
    here (the 4 episodes left over make no run), whose IQM is far above the single
    episodes' (0: a comparison with that one would flatter any arm)."""
    floor = tmp_path / "random.csv"
    write_floor(floor, {"quadruped_walk": FLOOR, "sweep_into": [1000.0] * 10})
    data, img = sweep / "data", sweep / "img"
    args = [str(sweep), "--data", str(data), "--img", str(img), "--reps", "500"]
    assert curves_module.main([*args, "--floor", str(floor), "quadruped_walk"]) == 0
    with open(data / "demo_aggregates.csv") as f:
        aggregates = {r["group"]: r for r in csv.DictReader(f)}
    random = aggregates["random"]
    assert random["runs"] == "3" and float(random["final_mean"]) == pytest.approx(130 / 3)
    assert float(random["final_iqm"]) == pytest.approx(stats.trim_mean([100, 10, 20], 0.25))
    assert stats.trim_mean(FLOOR, 0.25) < float(random["final_iqm"])
    p, _ = aggregates["aug_moving/goal"]["p_improvement_over_random"].split(" ", 1)
    wins = np.mean([[float(x > y) for y in (100, 10, 20)] for x in AUG])
    assert float(p) == pytest.approx(wins, abs=1e-3)
    assert aggregates["pebble/goal"]["p_improvement_over_random"]  # every arm, not one
    tables = (data / "demo_tables.md").read_text()
    assert "| random | none | 3 | " in tables and "nan" not in tables
    assert " over random" in tables
    with open(data / "demo_runs.csv") as f:  # the runs' CSV keeps only the runs
        assert not [r for r in csv.DictReader(f) if r["arm"] == "random"]
    assert (img / "demo_curves.png").stat().st_size and (img / "demo_profile.png").stat().st_size
    with pytest.raises(ValueError, match=r"0 episodes of domain 'mountaincar'.*sweep_into"):
        curves_module.main([*args, "--floor", str(floor), "mountaincar"])
