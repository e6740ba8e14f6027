"""Where a PEBBLE run's time goes: the recipe under py-spy, its samples summed per phase.

Run by hand, alone on the machine::

    python benchmarks/phases.py --config-name quadruped_walk_cpu -- collector.total_frames=20000
    python benchmarks/phases.py --profile run.txt   # only summarise a py-spy raw file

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


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--config-name", default="quadruped_walk_cpu")
    parser.add_argument("--rate", type=int, default=10)
    parser.add_argument("--profile", type=Path, default=None, help="summarise this raw profile")
    parser.add_argument("--run-dir", type=Path, default=None)
    parser.add_argument("overrides", nargs="*")
    args = parser.parse_args()
    summary = None
    if args.profile is None:
        run_dir = args.run_dir or Path(tempfile.mkdtemp(prefix="phases_")) / "run"
        args.profile = run_dir.parent / f"{run_dir.name}.pyspy.txt"
        py_spy = shutil.which("py-spy", path=str(Path(sys.executable).parent)) or "py-spy"
        command = [
            py_spy, "record", "--format", "raw", "--rate", str(args.rate),
            "--output", str(args.profile), "--",
            sys.executable, str(REPO / "recipes" / "pebble_aug.py"),
            f"--config-name={args.config_name}", f"run_dir={run_dir}", *args.overrides,
        ]  # fmt: skip
        subprocess.run(command, check=True)
        summary = run_dir / "summary.yaml"
    seconds = phase_seconds(args.profile, args.rate)
    total = sum(seconds.values())
    from torchrl_pref.modules.precision import cpu_kind, native_bf16

    print(f"{cpu_kind()}, native bf16 {native_bf16('cpu')}; profile {args.profile}")
    if summary is not None and summary.exists():
        from omegaconf import OmegaConf

        s = OmegaConf.load(summary)
        rate = s.frames / s.wall_s
        print(f"{s.frames} frames in {s.wall_s} s by the run's clock: {rate:.1f} frames/s")
    print(f"{'phase':<30} {'seconds':>8} {'share':>6}")
    for name, _ in PHASES:
        if name in seconds:
            print(f"{name:<30} {seconds[name]:8.1f} {seconds[name] / total:6.1%}")
    print(f"{'sampled in all':<30} {total:8.1f}")


if __name__ == "__main__":
    main()
