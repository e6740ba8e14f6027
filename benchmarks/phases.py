"""Where a PEBBLE run's time goes: the recipe under py-spy, its samples summed per phase.

Run by hand, alone on the machine::

    python benchmarks/phases.py --frames 20000     # each CPU preset in turn, 20k frames
    python benchmarks/phases.py --config-name quadruped_walk_cpu -- eval.video=false
    python benchmarks/phases.py --profile run.txt --summary run/summary.yaml --csv t.csv

The recipe runs as a user runs it (``recipes/pebble_aug.py`` and the overrides after
``--``), sampled by ``py-spy record --format raw`` (``--rate`` samples/s of the main
thread). Each sample goes to the first phase whose marker one of its frames holds
(``PHASES``, most specific first), so "reward training" excludes the augmentation it
calls. Printed: seconds and share per phase, with the run's own frames/s
(``summary.yaml``) and the CPU kind. The sampling costs the run about 1% at 10 Hz.
"""

from __future__ import annotations

import argparse
import collections
import csv
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]

#: (phase, markers): a sample is the first phase one of whose markers is in its stack.
PHASES: tuple[tuple[str, tuple[str, ...]], ...] = (
    ("augmentation", ("MotionMaskAugment",)),
    ("reward training", ("RewardTrainer.train",)),
    ("query selection", ("PreferenceRound.candidates", "select (torchrl_pref/feedback")),
    ("query clips", ("save_query_clips",)),
    ("relabel of the buffer", ("relabel (torchrl_pref/feedback/relabel.py",)),
    ("held-out reward scores", ("heldout_scores",)),
    ("learned reward of new steps", ("new_step_rewards",)),
    ("feedback round, other", ("PreferenceRound.__call__",)),
    ("kNN state entropy", ("StateEntropyReward",)),
    ("SAC update", ("sac_update",)),
    ("SAC batch sampling", ("sample (torchrl/data/replay_buffers", "attach_policy_frames")),
    ("evaluation", ("evaluate_policy", "record_eval_video")),
    (
        "rendering",
        (
            "_render (torchrl_pref/envs/domains.py",
            "MetaWorldFixes.render",
            "_add_pixel_observation",
        ),
    ),
    ("env physics and wrappers", ("_step (torchrl/envs/", "_reset (torchrl/envs/")),
    ("policy and collector", ("Collector.iterator", "BaseCollector.__iter__")),
    ("stores and SAC buffer", ("segment_steps", "transitions (", "extend (")),
    ("checkpoints", ("checkpoint",)),
    ("start-up and the rest", ("",)),
)


def phase_seconds(profile: Path, rate: int) -> dict[str, float]:
    """Seconds per phase of a py-spy raw profile (``stack count`` lines)."""
    seconds: dict[str, float] = collections.Counter()
    for line in profile.read_text().splitlines():
        if not line.strip():
            continue
        stack, count = line.rsplit(" ", 1)
        phase = next(name for name, markers in PHASES if any(m in stack for m in markers))
        seconds[phase] += int(count) / rate
    return dict(seconds)


def profile_run(config_name: str, rate: int, run_dir: Path, overrides: list[str]) -> Path:
    """Runs the recipe under py-spy; returns the raw profile's path."""
    profile = run_dir.parent / f"{run_dir.name}.pyspy.txt"
    py_spy = shutil.which("py-spy", path=str(Path(sys.executable).parent)) or "py-spy"
    command = [
        py_spy, "record", "--format", "raw", "--rate", str(rate), "--output", str(profile),
        "--", sys.executable, str(REPO / "recipes" / "pebble_aug.py"),
        f"--config-name={config_name}", f"run_dir={run_dir}", *overrides,
    ]  # fmt: skip
    subprocess.run(command, check=True)
    return profile


def print_table(
    profile: Path, rate: int, summary: Path | None, csv_path: Path | None = None
) -> None:
    """Seconds, share and frames/s per phase (the run's frames over the phase's seconds:
    the rate the run would have if this phase were all it did); also as CSV rows
    (``phase,seconds,share``) into ``csv_path``."""
    seconds = phase_seconds(profile, rate)
    total = sum(seconds.values())
    if csv_path is not None:
        with open(csv_path, "w", newline="") as f:
            writer = csv.writer(f)
            writer.writerow(["phase", "seconds", "share"])
            for name, _ in PHASES:
                if name in seconds:
                    writer.writerow(
                        [name, round(seconds[name], 1), round(seconds[name] / total, 4)]
                    )
    from torchrl_pref.modules.precision import cpu_kind, native_bf16

    print(f"{cpu_kind()}, native bf16 {native_bf16('cpu')}; profile {profile}")
    frames = None
    if summary is not None and summary.exists():
        from omegaconf import OmegaConf

        s = OmegaConf.load(summary)
        frames = s.frames
        rate_run = s.frames / s.wall_s
        print(f"{s.frames} frames in {s.wall_s} s by the run's clock: {rate_run:.1f} frames/s")
    print(f"{'phase':<30} {'seconds':>8} {'share':>6} {'frames/s':>9}")
    for name, _ in PHASES:
        if name in seconds:
            alone = f"{frames / seconds[name]:9.0f}" if frames else f"{'':>9}"
            print(f"{name:<30} {seconds[name]:8.1f} {seconds[name] / total:6.1%} {alone}")
    print(f"{'sampled in all':<30} {total:8.1f}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--config-name", nargs="+", default=["quadruped_walk_cpu", "sweep_into_cpu"],
        help="the presets, each run in turn",
    )  # fmt: skip
    parser.add_argument("--frames", type=int, default=None, help="collector.total_frames")
    parser.add_argument("--rate", type=int, default=10)
    parser.add_argument("--profile", type=Path, default=None, help="summarise this raw profile")
    parser.add_argument("--summary", type=Path, default=None, help="its run's summary.yaml")
    parser.add_argument("--run-dir", type=Path, default=None, help="one preset's run directory")
    parser.add_argument("--csv", type=Path, default=None, help="the table as CSV (one run)")
    parser.add_argument("overrides", nargs="*")
    args = parser.parse_args()
    if args.profile is not None:
        print_table(args.profile, args.rate, args.summary, args.csv)
        return
    if (args.run_dir or args.csv) and len(args.config_name) > 1:
        parser.error("--run-dir and --csv name one run: give one --config-name with them")
    overrides = list(args.overrides)
    if args.frames is not None:
        overrides.append(f"collector.total_frames={args.frames}")
    for config_name in args.config_name:
        run_dir = args.run_dir or Path(tempfile.mkdtemp(prefix="phases_")) / "run"
        print(f"== {config_name}", flush=True)
        profile = profile_run(config_name, args.rate, run_dir, overrides)
        print_table(profile, args.rate, run_dir / "summary.yaml", args.csv)


if __name__ == "__main__":
    main()
