"""Aggregate a sweep of recipe runs: one CSV row per run, rliable's IQM curves and intervals.

The runs come from Hydra multirun (``recipes/config/demo_study.yaml``, two jobs at a time
through the joblib launcher; a finished run is skipped)::

    python recipes/pebble_aug.py --config-name demo_study -m arm=aug_moving,pebble seed=0,1,2
    python recipes/learning_curves.py runs/demo_study     # collect the runs into docs/data, plot
    python recipes/learning_curves.py                     # plot again from docs/data's CSVs
    python recipes/learning_curves.py runs/ceiling --floor docs/data/random_policy_returns.csv \
        quadruped_walk                                    # beside the random policy

Every run directory ``<runs>/<arm>_<teacher>/seed<S>`` holds the recipe's
``summary.yaml`` and ``evaluations.csv``. Seeds >= ``--max-seed`` (default 100: the tuning
seeds) are left out; every other finished run is reported, whatever it gave. Aggregates
follow Agarwal et al. (2021) with ``rliable``: the interquartile mean (IQM) with stratified
bootstrap 95% intervals, the probability of improvement of one arm over another, and
performance profiles (the fraction of runs above each score).
"""

from __future__ import annotations

import argparse
import re
import sys
from pathlib import Path

import numpy as np
from report import (
    ARM_NAMES,
    NO_TEACHER_ARMS,
    SUMMARY,
    read_csv,
    read_evaluations,
    read_summary,
    write_csv,
)

from torchrl_pref.studies.aggregate import iqm_interval, probability_of_improvement

#: The columns of the one-row-per-run CSV.
RUN_COLUMNS = (
    "arm",
    "teacher",
    "seed",
    "final_eval_return",
    "final_eval_success",
    "eval_return_after_pretraining",
    "heldout_accuracy",
    "heldout_flag_accuracy",
    "labels",
    "equal_labels",
    "wall_s",
    "cpu",
    "cpu_capability",
    "reward_precision",
)
#: Columns that stay text when the CSVs are read back.
TEXT_COLUMNS = ("arm", "teacher", "kind", "cpu", "cpu_capability", "reward_precision")
_RUN_DIR = re.compile(r"(?P<arm>[a-z0-9]+(?:_[a-z0-9]+)*?)_(?P<teacher>[a-z]+)$")


def read_runs(root: Path, max_seed: int = 100) -> list[dict]:
    """One dict per finished run under ``root`` (a ``summary.yaml`` with a final eval)."""
    runs = []
    for summary_path in sorted(root.glob(f"*/seed*/{SUMMARY}")):
        run_dir = summary_path.parent
        seed = int(run_dir.name.removeprefix("seed"))
        match = _RUN_DIR.match(run_dir.parent.name)
        if seed >= max_seed or match is None:
            continue
        summary = read_summary(run_dir)
        if summary.get("final_eval_return") is None:
            continue  # stopped before its final evaluation
        arm, teacher = match["arm"], match["teacher"]
        runs.append(
            {
                "arm": arm,
                "teacher": "none" if arm in NO_TEACHER_ARMS else teacher,
                "seed": seed,
                "final_eval_return": summary["final_eval_return"],
                "final_eval_success": summary.get("final_eval_success"),
                "eval_return_after_pretraining": summary.get("eval_return_after_pretraining"),
                "heldout_accuracy": summary.get("reward_heldout_accuracy"),
                "heldout_flag_accuracy": summary.get("reward_heldout_goal_accuracy"),
                "labels": summary.get("labels"),
                "equal_labels": summary.get("equal_labels", last_logged(run_dir, "feedback/equal")),
                "wall_s": summary.get("wall_s"),
                "cpu": summary.get("cpu", ""),
                "cpu_capability": summary.get("cpu_capability", ""),
                "reward_precision": summary.get("reward_precision", ""),
                "evaluations": read_evaluations(run_dir),
            }
        )
    return runs


def last_logged(run_dir: Path, name: str) -> float | None:
    """The last value of a scalar the recipe's CSV logger wrote (runs before the summary had it)."""
    for path in run_dir.glob(f"logs/*/scalars/{name}.csv"):
        rows = path.read_text().split()
        return float(rows[-1].split(",")[1]) if rows else None
    return None


def write_evaluations(path: Path, runs: list[dict]) -> None:
    rows = [
        {
            "arm": r["arm"],
            "teacher": r["teacher"],
            "seed": r["seed"],
            "frames": f,
            "kind": k,
            "return": v,
        }
        for r in runs
        for k, points in r["evaluations"].items()
        for f, v in points
    ]
    write_csv(path, rows, ["arm", "teacher", "seed", "frames", "kind", "return"])


def read_collected(data: Path, prefix: str) -> list[dict]:
    """The runs as :func:`read_runs` gives them, from the CSVs a collection wrote."""
    runs, by_key = [], {}
    for run in read_csv(data / f"{prefix}_runs.csv", text_columns=TEXT_COLUMNS):
        run["evaluations"] = {}
        runs.append(run)
        by_key[(run["arm"], run["teacher"], run["seed"])] = run
    for row in read_csv(data / f"{prefix}_evaluations.csv", text_columns=TEXT_COLUMNS):
        run = by_key[(row["arm"], row["teacher"], row["seed"])]
        run["evaluations"].setdefault(row["kind"], []).append((row["frames"], float(row["return"])))
    return runs


def floor_runs(path: Path, domain: str, episodes: int = 10) -> list[dict]:
    """The uniform random policy as runs of an arm ``random``: its episodes on ``domain``
    (``scripts/random_policy_returns.py``'s CSV) in consecutive groups of ``episodes``,
    each group's mean return a run's final eval. A run's final eval is the mean of its
    final episodes, so the floor and the runs are compared on one scale (the IQM of single
    episodes is not: a bimodal domain's random episodes give a far lower one).
    """
    rows = read_csv(path, text_columns=("domain",))
    returns = [float(r["return"]) for r in rows if r["domain"] == domain]
    if len(returns) < episodes:
        found = sorted({r["domain"] for r in rows})
        raise ValueError(
            f"{path} has {len(returns)} episodes of domain {domain!r} (domains: {found}); "
            f"--floor-episodes={episodes} needs at least that many."
        )
    return [
        {
            **dict.fromkeys(RUN_COLUMNS),
            "arm": "random",
            "teacher": "none",
            "seed": group,
            "final_eval_return": float(np.mean(returns[group * episodes : (group + 1) * episodes])),
            "cpu": "",
            "evaluations": {},
        }
        for group in range(len(returns) // episodes)
    ]


def group_name(run: dict) -> str:
    return run["arm"] if run["teacher"] == "none" else f"{run['arm']}/{run['teacher']}"


def curve_rows(groups: dict[str, list[dict]], reps: int) -> list[dict]:
    """IQM and 95% interval of the periodic evals per group and step (seeds sharing a step)."""
    rows = []
    for name, runs in groups.items():
        frames = sorted({f for r in runs for f, _ in r["evaluations"].get("periodic", [])})
        for step in frames:
            values = [v for r in runs for f, v in r["evaluations"].get("periodic", []) if f == step]
            if len(values) < len(runs):
                continue  # a step not every run reached
            iqm, low, high = iqm_interval(values, reps)
            rows.append(
                {
                    "group": name,
                    "frames": step,
                    "iqm": iqm,
                    "low": low,
                    "high": high,
                    "runs": len(values),
                }
            )
    return rows


def aggregate_rows(groups: dict[str, list[dict]], reps: int) -> list[dict]:
    rows = []
    for name, runs in groups.items():
        finals = np.array([r["final_eval_return"] for r in runs])
        iqm, low, high = iqm_interval(finals, reps)
        after = [r["eval_return_after_pretraining"] for r in runs]
        reached = sum(1 for r in runs if r["final_eval_return"] >= 80)
        rows.append(
            {
                "group": name,
                "runs": len(runs),
                "seeds": " ".join(str(r["seed"]) for r in runs),
                "final_iqm": iqm,
                "final_low": low,
                "final_high": high,
                "final_mean": float(finals.mean()),
                "final_median": float(np.median(finals)),
                "runs_at_80_or_more": reached,
                "after_pretraining_mean": float(
                    np.mean([a for a in after if a is not None] or [np.nan])
                ),
                "median_wall_s": float(
                    np.median([r["wall_s"] for r in runs if r["wall_s"] is not None] or [np.nan])
                ),
            }
        )
    return rows


def plot_curves(
    curves: list[dict], groups: dict[str, list[dict]], aggregates: list[dict], path: Path
) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8, 5))
    for i, name in enumerate(groups):
        line = [r for r in curves if r["group"] == name]
        if not line:  # the random floor: no periodic evals, its final IQM as a band
            row = next(r for r in aggregates if r["group"] == name)
            ax.axhline(row["final_iqm"], color=f"C{i}", ls="--", label=f"{name} (n={row['runs']})")
            ax.axhspan(row["final_low"], row["final_high"], color=f"C{i}", alpha=0.15)
            continue
        x = np.array([r["frames"] for r in line])
        color = f"C{i}"
        ax.plot(
            x,
            [r["iqm"] for r in line],
            marker="o",
            color=color,
            label=f"{name} (n={line[-1]['runs']})",
        )
        ax.fill_between(
            x, [r["low"] for r in line], [r["high"] for r in line], color=color, alpha=0.2
        )
        after = [
            (r["evaluations"]["after_pretraining"][0])
            for r in groups[name]
            if r["evaluations"].get("after_pretraining")
        ]
        if after:
            ax.scatter(
                [np.median([f for f, _ in after])],
                [np.median([v for _, v in after])],
                marker="x",
                s=90,
                color=color,
                zorder=5,
            )
    ax.scatter([], [], marker="x", color="k", label="median eval right after pre-training")
    ax.set_xlabel("env steps")
    ax.set_ylabel("eval return (true reward), IQM and 95% bootstrap interval")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_profiles(groups: dict[str, list[dict]], path: Path, reps: int) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from rliable import library as rly
    from rliable import plot_utils

    scores = {
        n: np.array([r["final_eval_return"] for r in runs]).reshape(-1, 1)
        for n, runs in groups.items()
    }
    finals = np.concatenate([v.ravel() for v in scores.values()])
    taus = np.linspace(min(finals.min(), -100.0), max(finals.max(), 100.0), 81)
    np.random.seed(0)  # noqa: NPY002
    profiles, intervals = rly.create_performance_profile(scores, taus, reps=reps)
    fig, ax = plt.subplots(figsize=(8, 5))
    plot_utils.plot_performance_profiles(
        profiles,
        taus,
        performance_profile_cis=intervals,
        colors={n: f"C{i}" for i, n in enumerate(groups)},
        xlabel="final eval return (tau)",
        ax=ax,
    )
    ax.legend(list(groups), fontsize=8, loc="lower left")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


#: The comparisons made when none is given: P(first > second) of the final returns.
COMPARISONS = (
    ("aug_moving/goal", "pebble/goal"),
    ("aug_static/goal", "pebble/goal"),
    ("aug_moving/oracle", "pebble/oracle"),
    ("aug_moving/goal", "aug_moving_all_ties/goal"),
    ("aug_moving/goal", "constant_cost"),
    ("pebble/goal", "constant_cost"),
)


def _cell(value, fmt: str = "{:.2f}") -> str:
    return "" if value is None or value == "" else fmt.format(value)


def ties(run: dict) -> str:
    equal, labels = run.get("equal_labels"), run.get("labels")
    if equal in (None, "") or not labels:
        return ""
    return f"{int(equal)} of {int(labels)}"


def markdown_tables(runs: list[dict], aggregates: list[dict]) -> str:
    """The aggregate table and the one-row-per-run table of docs/results.md."""
    by_group = {}
    for run in runs:
        by_group.setdefault(group_name(run), run)
    lines = [
        "| arm | teacher | runs | final eval IQM [95% CI] | mean | >= 80 | flag reached "
        "(mean) | eval after pre-training (mean) | P(> the arm named) [95% CI] "
        "| median wall |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for row in aggregates:
        run = by_group[row["group"]]
        improvement = "; ".join(
            f"{v} over {k.removeprefix('p_improvement_over_')}"
            for k, v in row.items()
            if k.startswith("p_improvement_over_") and v
        )
        success = [r["final_eval_success"] for r in runs if group_name(r) == row["group"]]
        success = [v for v in success if v not in (None, "")]
        wall = None if np.isnan(row["median_wall_s"]) else row["median_wall_s"]
        after = None if np.isnan(row["after_pretraining_mean"]) else row["after_pretraining_mean"]
        lines.append(
            f"| {ARM_NAMES.get(run['arm'], run['arm'])} | {run['teacher']} | {row['runs']} | "
            f"{row['final_iqm']:.1f} [{row['final_low']:.1f}, {row['final_high']:.1f}] | "
            f"{row['final_mean']:.1f} | {row['runs_at_80_or_more']} of {row['runs']} | "
            f"{_cell(np.mean(success) if success else None, '{:.0%}')} | "
            f"{_cell(after, '{:.1f}')} | {improvement} | "
            f"{_cell(wall, '{:.0f} s')} |"
        )
    lines += [
        "",
        "| arm | teacher | seed | final eval (10 episodes) | flag reached | eval after "
        "pre-training | held-out accuracy | held-out flag pairs | ties | wall | CPU |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for run in sorted(runs, key=lambda r: (group_name(r), r["seed"])):
        lines.append(
            f"| {ARM_NAMES.get(run['arm'], run['arm'])} | {run['teacher']} | {run['seed']} | "
            f"{run['final_eval_return']:.1f} | {_cell(run['final_eval_success'], '{:.0%}')} | "
            f"{_cell(run['eval_return_after_pretraining'], '{:.1f}')} | "
            f"{_cell(run['heldout_accuracy'])} | {_cell(run['heldout_flag_accuracy'])} | "
            f"{ties(run)} | {_cell(run['wall_s'], '{:.0f} s')} | {run['cpu']} {_capability(run)}|"
        )
    return "\n".join(lines) + "\n"


def _capability(run: dict) -> str:
    """``(AVX2, float32) `` beside the CPU model, where the run wrote its kind."""
    kind = [str(run[k]) for k in ("cpu_capability", "reward_precision") if run.get(k)]
    return f"({', '.join(kind)}) " if kind else ""


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "runs",
        type=Path,
        nargs="?",
        default=None,
        help="a sweep to collect (default: none, plot from the CSVs under --data)",
    )
    parser.add_argument("--data", type=Path, default=Path("docs/data"), help="where the CSVs go")
    parser.add_argument("--img", type=Path, default=Path("docs/img"), help="where the figures go")
    parser.add_argument("--prefix", default="demo")
    parser.add_argument("--max-seed", type=int, default=100, help="seeds from here on tune")
    parser.add_argument("--reps", type=int, default=20_000, help="bootstrap resamples")
    parser.add_argument(
        "--compare",
        nargs=2,
        action="append",
        metavar=("X", "Y"),
        help="P(X > Y) of the final returns (repeatable; default: the COMPARISONS)",
    )
    parser.add_argument(
        "--floor",
        nargs=2,
        metavar=("CSV", "DOMAIN"),
        help="the random policy's episodes on DOMAIN (scripts/random_policy_returns.py's CSV) "
        "as an arm 'random', every arm compared with it",
    )
    parser.add_argument("--floor-episodes", type=int, default=10, help="episodes per floor run")
    args = parser.parse_args(argv)
    if args.runs is not None:
        runs = read_runs(args.runs, args.max_seed)
        if not runs:
            print(f"no finished run under {args.runs}", file=sys.stderr)
            return 1
        args.data.mkdir(parents=True, exist_ok=True)
        write_csv(args.data / f"{args.prefix}_runs.csv", runs, RUN_COLUMNS)
        write_evaluations(args.data / f"{args.prefix}_evaluations.csv", runs)
    elif (args.data / f"{args.prefix}_runs.csv").exists():
        runs = read_collected(args.data, args.prefix)
    else:
        print(
            f"no {args.prefix}_runs.csv under {args.data}: collect a sweep first", file=sys.stderr
        )
        return 1
    comparisons = list(args.compare or COMPARISONS)
    if args.floor:  # not written to the runs' CSV: its source is the floor's own
        floor = floor_runs(Path(args.floor[0]), args.floor[1], args.floor_episodes)
        comparisons += [(name, "random") for name in sorted({group_name(r) for r in runs})]
        runs = runs + floor
    groups: dict[str, list[dict]] = {}
    for run in sorted(runs, key=lambda r: (group_name(r), r["seed"])):
        groups.setdefault(group_name(run), []).append(run)
    args.img.mkdir(parents=True, exist_ok=True)
    curves = curve_rows(groups, args.reps)
    write_csv(args.data / f"{args.prefix}_curves.csv", curves)
    aggregates = aggregate_rows(groups, args.reps)
    for x, y in comparisons:
        if x not in groups or y not in groups:
            continue
        p, low, high = probability_of_improvement(
            np.array([r["final_eval_return"] for r in groups[x]]),
            np.array([r["final_eval_return"] for r in groups[y]]),
            args.reps,
        )
        column = "p_improvement_over_" + y.replace("/", "_")
        for row in aggregates:
            if row["group"] == x:
                row[column] = f"{p:.3f} [{low:.3f}, {high:.3f}]"
            else:
                row.setdefault(column, "")
        print(f"P({x} > {y}) = {p:.3f}, 95% interval [{low:.3f}, {high:.3f}]")
    columns = list(dict.fromkeys(k for row in aggregates for k in row))
    write_csv(args.data / f"{args.prefix}_aggregates.csv", aggregates, columns)
    (args.data / f"{args.prefix}_tables.md").write_text(markdown_tables(runs, aggregates))
    plot_curves(curves, groups, aggregates, args.img / f"{args.prefix}_curves.png")
    plot_profiles(groups, args.img / f"{args.prefix}_profile.png", min(args.reps, 2000))
    for row in aggregates:
        print(
            f"{row['group']:>18}: n={row['runs']}, final IQM {row['final_iqm']:.1f} "
            f"[{row['final_low']:.1f}, {row['final_high']:.1f}], "
            f">= 80 in {row['runs_at_80_or_more']}"
        )
    print(f"wrote {args.prefix}_*.csv and _tables.md under {args.data}, figures under {args.img}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
