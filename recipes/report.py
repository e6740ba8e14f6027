"""The one reader and writer of every results file of the recipes, and how they name arms.

Run directories get ``evaluations.csv`` (:func:`record_evaluation`) and ``summary.yaml``
(:func:`write_summary`, read back by :func:`read_summary` only);
the studies write CSV tables (:func:`write_csv`, atomically) that the docs and the
learning-curve and reward-recovery reports read back (:func:`read_csv`, numbers parsed).
"""

from __future__ import annotations

import csv
import os
from pathlib import Path

from omegaconf import DictConfig, OmegaConf

from torchrl_pref.data.integrity import safe_append_text, safe_write_text

#: A run's summary, written once at its end (a finished run is one with its final eval).
SUMMARY = "summary.yaml"

#: How tables and messages name each arm of the demo study.
ARM_NAMES = {
    "aug_moving": "PEBBLE + augmentation (moving)",
    "aug_static": "PEBBLE + augmentation (static)",
    "pebble": "PEBBLE",
    "sac_true": "SAC, true reward (ceiling)",
    "aug_moving_all_ties": "PEBBLE + augmentation, every label a tie",
    "constant_cost": "SAC, -1 a step (no reward model)",
}

#: Arms that ask no labels: their runs are grouped without a teacher.
NO_TEACHER_ARMS = frozenset({"sac_true", "constant_cost"})


def parse_cell(text: str, key: str = "", text_columns: tuple[str, ...] = ()):
    """A CSV cell as written: an int, a float, ``None`` for an empty cell, else the text."""
    if key in text_columns:
        return text
    for kind in (int, float):
        try:
            return kind(text)
        except ValueError:
            pass
    return None if text == "" else text


def read_csv(path: Path, text_columns: tuple[str, ...] = ()) -> list[dict]:
    """The rows of a results CSV, numbers parsed (``text_columns`` stay text)."""
    with open(path, newline="") as f:
        return [
            {k: parse_cell(v, k, text_columns) for k, v in row.items()} for row in csv.DictReader(f)
        ]


def write_csv(path: Path, rows: list[dict], columns=None) -> None:
    """All rows, atomically: a kill mid-write leaves the previous file. Without
    ``columns``, every key any row has, in order of first appearance (rows written before
    a column existed get it empty, and a new row's new column is never dropped)."""
    columns = list(columns or dict.fromkeys(key for row in rows for key in row))
    tmp = Path(path).with_suffix(".csv.tmp")
    with open(tmp, "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=columns, extrasaction="ignore")
        writer.writeheader()
        writer.writerows(rows)
    os.replace(tmp, path)


def record_evaluation(run_dir: Path, frames: int, kind: str, evaluation: dict) -> None:
    """Append an evaluation to ``run_dir/evaluations.csv``, whatever the logger backend."""
    path = Path(run_dir) / "evaluations.csv"
    header = "" if path.exists() else "frames,kind,return,success\n"
    success = evaluation.get("eval/success", "")
    row = f"{frames},{kind},{evaluation['eval/return']},{success}\n"
    safe_append_text(path, header + row, run_dir)  # a link there is refused, never followed


def write_summary(run_dir: Path, summary: dict) -> Path:
    """``run_dir/summary.yaml``: whole or absent (:func:`read_summary` never sees half a
    file), and never written through a link."""
    text = OmegaConf.to_yaml(OmegaConf.create(summary))
    return safe_write_text(Path(run_dir) / SUMMARY, text, run_dir)


def read_summary(run_dir: Path) -> dict | None:
    """The run's ``summary.yaml`` as :func:`write_summary` wrote it; ``None`` without one."""
    path = Path(run_dir) / SUMMARY
    if not path.exists():
        return None
    return OmegaConf.to_container(OmegaConf.load(path))


def read_evaluations(run_dir: Path) -> dict[str, list[tuple[int, float]]]:
    """``kind -> [(frames, return), ...]`` of one run's ``evaluations.csv``."""
    out: dict[str, list[tuple[int, float]]] = {}
    for row in read_csv(run_dir / "evaluations.csv", text_columns=("kind",)):
        out.setdefault(row["kind"], []).append((int(row["frames"]), float(row["return"])))
    return out


def describe_run(summary: dict, cfg: DictConfig) -> str:
    """What a run reached, in plain words, beside what to compare it with."""
    final, after = summary["final_eval_return"], summary["eval_return_after_pretraining"]
    minutes = summary["wall_s"] / 60
    cpu = f"{summary['cpu']} ({summary.get('cpu_capability', '?')})"
    lines = [
        f"Finished {summary['frames']} frames in {minutes:.1f} min on {cpu}; reward nets in "
        f"{summary.get('reward_precision', '?')}."
    ]
    if final is not None:
        success = summary.get("final_eval_success")
        reached = "" if success is None else f", reaching the goal in {success:.0%} of them"
        teacher = cfg.teacher.get("preset", cfg.teacher.kind)
        if cfg.reward.learned:
            reward = f"the reward learned from {summary['labels']} labels (teacher '{teacher}')"
        elif cfg.reward.get("constant") is not None:
            reward = f"a constant reward of {cfg.reward.constant} a step (no reward model)"
        else:
            reward = "the true reward"
        lines.append(
            f"The final policy, trained on {reward}, scored {final:.1f} on average over "
            f"{cfg.eval.final_episodes} evaluation episodes{reached}."
        )
    if after is not None:
        lines.append(f"Right after unsupervised pre-training it scored {after:.1f}.")
    accuracy = summary.get("reward_heldout_accuracy")
    if accuracy is not None:
        goal = summary.get("reward_heldout_goal_accuracy")
        goal_text = "" if goal is None else f" and {goal:.0%} of those where one reaches the goal"
        lines.append(
            f"On episodes that never gave a query, the learned reward orders {accuracy:.0%} of "
            f"the pairs as the true return does{goal_text}."
        )
    lines += documented_results(cfg)
    lines.append(f"Files: {summary['run_dir']} (summary.yaml, evaluations.csv, queries/, logs/).")
    return "\n".join(lines)


#: The demo sweep's aggregates (``recipes/learning_curves.py``), committed with the docs.
DEMO_AGGREGATES = Path(__file__).resolve().parents[1] / "docs" / "data" / "demo_aggregates.csv"


def documented_results(cfg: DictConfig, path: Path = DEMO_AGGREGATES) -> list[str]:
    """What docs/results.md measured at the demo's scale, for the same teacher, in one line."""
    demo = OmegaConf.load(Path(__file__).resolve().parent / "config" / "demo.yaml")
    demo_scale = (
        cfg.env.domain == demo.env.domain
        and cfg.collector.total_frames == demo.collector.total_frames
    )
    if not demo_scale or not path.exists():
        return ["Compare with docs/results.md (every arm, several seeds, rliable aggregates)."]
    teacher = cfg.teacher.get("preset", cfg.teacher.kind)
    rows = {row["group"]: row for row in read_csv(path)}
    parts = []
    for arm, name in ARM_NAMES.items():
        row = rows.get(arm if arm in NO_TEACHER_ARMS else f"{arm}/{teacher}")
        if row:
            parts.append(
                f"{name} {row['final_iqm']:.1f} [{row['final_low']:.1f}, "
                f"{row['final_high']:.1f}], >= 80 in {row['runs_at_80_or_more']} of "
                f"{row['runs']}"
            )
    if not parts:
        return [f"docs/results.md has no demo runs with teacher '{teacher}' to compare with."]
    return [
        f"Measured at this scale (docs/results.md, final eval IQM [95% CI] over seeds, teacher "
        f"'{teacher}'): " + "; ".join(parts) + "."
    ]
