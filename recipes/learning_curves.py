"""Learning curves: PEBBLE vs PEBBLE + augmentation vs SAC on the true reward, over seeds.

Runs ``recipes/pebble_aug.py`` for every arm and seed (skipping runs already finished),
then plots the true-reward eval return against env steps: mean and 95% CI over seeds,
with the eval right after unsupervised pre-training marked, since pre-training alone can
solve MountainCar. Reads each run's ``evaluations.csv``, which the recipe writes whatever
the logger backend (csv, wandb offline, tensorboard)::

    python recipes/learning_curves.py --config-name demo --seeds 3          # CPU, ~1 h
    python recipes/learning_curves.py --config-name mountaincar --seeds 5 device=cuda
    python recipes/learning_curves.py --plot-only --out runs/curves/demo     # replot
"""

from __future__ import annotations

import argparse
import csv
import math
import re
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
#: arm name -> the overrides that make it
ARMS = {
    "PEBBLE + augmentation": ["reward.augment=true"],
    "PEBBLE": ["reward.augment=false"],
    "SAC, true reward (ceiling)": ["reward.learned=false"],
}


def slug(arm: str) -> str:
    return re.sub(r"[^a-z0-9]+", "_", arm.lower()).strip("_")


def read_evaluations(run_dir: Path) -> dict[str, list[tuple[int, float]]]:
    """``kind -> [(frames, return), ...]`` of one run."""
    out: dict[str, list[tuple[int, float]]] = {}
    with open(run_dir / "evaluations.csv") as f:
        for row in csv.DictReader(f):
            out.setdefault(row["kind"], []).append((int(row["frames"]), float(row["return"])))
    return out


def mean_ci(values: np.ndarray) -> tuple[float, float]:
    from scipy import stats

    if values.size < 2:
        return float(values.mean()), math.nan
    half = stats.t.ppf(0.975, values.size - 1) * values.std(ddof=1) / math.sqrt(values.size)
    return float(values.mean()), float(half)


def curves(out: Path) -> list[dict]:
    """One row per arm and eval step: mean, CI half-width, number of seeds, seed values."""
    rows = []
    for arm in ARMS:
        runs = sorted((out / slug(arm)).glob("seed*/evaluations.csv"))
        evaluations = [read_evaluations(r.parent) for r in runs]
        if not evaluations:
            continue
        by_frame: dict[tuple[str, int], list[float]] = {}
        for run in evaluations:
            for kind in ("after_pretraining", "periodic", "final"):
                for frames, value in run.get(kind, []):
                    by_frame.setdefault((kind, frames), []).append(value)
        for (kind, frames), values in sorted(by_frame.items(), key=lambda kv: kv[0][1]):
            mean, half = mean_ci(np.array(values))
            rows.append(
                {
                    "arm": arm,
                    "kind": kind,
                    "frames": frames,
                    "mean": mean,
                    "ci95": half,
                    "seeds": len(values),
                    "values": " ".join(f"{v:.2f}" for v in values),
                }
            )
    return rows


def plot(rows: list[dict], path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8, 5))
    for i, arm in enumerate(ARMS):
        line = [r for r in rows if r["arm"] == arm and r["kind"] in ("periodic", "final")]
        if not line:
            continue
        x = np.array([r["frames"] for r in line])
        y = np.array([r["mean"] for r in line])
        ci = np.nan_to_num(np.array([r["ci95"] for r in line]))
        color = f"C{i}"
        ax.plot(x, y, marker="o", color=color, label=f"{arm} (n={line[-1]['seeds']})")
        ax.fill_between(x, y - ci, y + ci, color=color, alpha=0.2)
        for r in rows:
            if r["arm"] == arm and r["kind"] == "after_pretraining":
                ax.scatter([r["frames"]], [r["mean"]], marker="x", s=90, color=color, zorder=5)
    ax.scatter([], [], marker="x", color="k", label="eval right after pre-training")
    ax.set_xlabel("env steps")
    ax.set_ylabel("eval return (true reward)")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--config-name", default="demo")
    parser.add_argument("--seeds", type=int, default=3)
    parser.add_argument("--out", type=Path, default=None, help="default runs/curves/<config>")
    parser.add_argument("--plot-only", action="store_true")
    parser.add_argument("overrides", nargs="*", help="recipe overrides, e.g. device=cuda")
    args = parser.parse_args(argv)
    out = args.out or Path("runs") / "curves" / args.config_name
    out.mkdir(parents=True, exist_ok=True)
    if not args.plot_only:
        for arm, arm_overrides in ARMS.items():
            for seed in range(args.seeds):
                run_dir = out / slug(arm) / f"seed{seed}"
                if (run_dir / "summary.yaml").exists():
                    continue
                cmd = [sys.executable, str(HERE / "pebble_aug.py"), "--config-name"]
                cmd += [args.config_name, *arm_overrides, f"seed={seed}", f"run_dir={run_dir}"]
                cmd += [f"hydra.run.dir={run_dir}/hydra", "logger.backend=csv", *args.overrides]
                tic = time.perf_counter()
                print(f"{arm}, seed {seed}: {' '.join(cmd[2:])}", flush=True)
                subprocess.run(cmd, check=True, stderr=subprocess.DEVNULL)
                print(f"  done in {time.perf_counter() - tic:.0f} s", flush=True)
    rows = curves(out)
    if not rows:
        print(f"no evaluations.csv under {out}", file=sys.stderr)
        return 1
    with open(out / "curves.csv", "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    plot(rows, out / "curves.png", f"{args.config_name}: eval return, mean and 95% CI")
    print(f"wrote {out / 'curves.csv'} and {out / 'curves.png'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
