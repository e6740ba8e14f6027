"""Markdown tables for docs/results.md from the study's and the curves' CSV files.

Usage::

    python scripts/results_tables.py --study runs/reward_recovery/mountaincar/summary.csv \
        --curves runs/curves/demo/curves.csv
"""

from __future__ import annotations

import argparse
import csv
import math
from pathlib import Path

STUDY_COLUMNS = [
    ("heldout_accuracy", "pref. acc."),
    ("goal_accuracy", "goal pairs"),
    ("spearman_step", "Spearman step"),
    ("pearson_segment", "Pearson segment"),
    ("invariance_noise", "inv. noise"),
    ("invariance_shift", "inv. shift"),
    ("invariance_distractor", "inv. distractor"),
]


def cell(mean: str, ci: str) -> str:
    mean_f, ci_f = float(mean), float(ci) if ci not in ("", None) else math.nan
    if math.isnan(mean_f):
        return "n/a"
    return f"{mean_f:.3f} ± {ci_f:.3f}" if not math.isnan(ci_f) else f"{mean_f:.3f}"


def study_table(path: Path) -> str:
    with open(path) as f:
        rows = list(csv.DictReader(f))
    head = "| variant | labels | seeds | " + " | ".join(t for _, t in STUDY_COLUMNS) + " |"
    lines = [head, "|" + "---|" * (3 + len(STUDY_COLUMNS))]
    for r in sorted(rows, key=lambda r: (int(r["budget"]), r["variant"])):
        cells = [cell(r[m], r[f"{m}_ci95"]) for m, _ in STUDY_COLUMNS]
        lines.append(
            f"| {r['variant']} | {r['budget']} | {r['seeds']} | " + " | ".join(cells) + " |"
        )
    return "\n".join(lines)


def curves_table(path: Path) -> str:
    with open(path) as f:
        rows = list(csv.DictReader(f))
    lines = [
        "| arm | eval after pre-training | final eval | final, every seed |",
        "|---|---|---|---|",
    ]
    for arm in dict.fromkeys(r["arm"] for r in rows):
        pre = [r for r in rows if r["arm"] == arm and r["kind"] == "after_pretraining"]
        final = [r for r in rows if r["arm"] == arm and r["kind"] == "final"]
        if not final:
            continue
        pre_cell = cell(pre[0]["mean"], pre[0]["ci95"]) if pre else "n/a"
        fin = final[-1]
        lines.append(
            f"| {arm} | {pre_cell} | {cell(fin['mean'], fin['ci95'])} (n={fin['seeds']}) | "
            f"{fin['values']} |"
        )
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--study", type=Path)
    parser.add_argument("--curves", type=Path)
    args = parser.parse_args()
    if args.study:
        print(study_table(args.study), end="\n\n")
    if args.curves:
        print(curves_table(args.curves))


if __name__ == "__main__":
    main()
