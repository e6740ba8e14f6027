"""recipes/reward_recovery.py at a tiny size: every run in the CSV, CIs, plots, cached data."""

from __future__ import annotations

import csv
import math
import re
import subprocess
import sys

import pytest
import torch

from tests.recipes.test_pebble_aug import REPO

TINY = [
    "episodes=6",
    "max_steps=120",
    "seeds=2",
    "budgets=[12,24]",
    "epochs=2",
    "heldout_pairs=40",
    "segment=8",
    "batch_pairs=8",
    "ablation_budget=12",
]


def run_study(tmp_path, *extra, ok=True):
    cmd = [sys.executable, str(REPO / "recipes" / "reward_recovery.py"), *TINY, *extra]
    cmd += [f"cache_dir={tmp_path / 'cache'}", f"out_dir={tmp_path / 'out'}"]
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=600, cwd=tmp_path)
    assert (done.returncode == 0) == ok, done.stderr[-3000:]
    return done.stdout if ok else done.stderr


@pytest.mark.slow  # the whole study at a tiny size: ~5 min on 2 cores (study tooling, opt-in)
def test_study_writes_every_run_and_the_summary(tmp_path):
    first = run_study(
        tmp_path, "distractor.budgets=[12]", "distractor.variants=[none,moving]",
        "distractor.textures=2",
    )  # fmt: skip
    assert "collected" in first
    with open(tmp_path / "out" / "distractor.csv") as f:
        cued = list(csv.DictReader(f))
    assert {(r["variant"], r["seed"]) for r in cued} == {
        (v, s) for v in ("none", "moving") for s in "01"
    }
    for row in cued:
        views = [
            float(row[f"accuracy_{k}"]) for k in ("clean", "consistent", "neutral", "inverted")
        ]
        assert all(0 <= v <= 1 for v in views)
        assert math.isclose(float(row["drop"]), views[2] - views[3], abs_tol=1e-9)
    with open(tmp_path / "out" / "results.csv") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 2 * (2 * 3 + 2)  # seeds x (budgets x variants + ablations)
    assert (
        "| any | no pixels: -sum a^2 | none | 1 | " in (tmp_path / "out" / "tables.md").read_text()
    )
    assert {r["teacher"] for r in rows} == {"oracle"}
    main = {(v, b, s) for v in ("none", "moving", "static") for b in ("12", "24") for s in "01"}
    ablations = {(v, "12", s) for v in ("moving_sigma3", "moving_detached") for s in "01"}
    assert {(r["variant"], r["budget"], r["seed"]) for r in rows} == main | ablations
    for row in rows:
        assert 0 <= float(row["heldout_accuracy"]) <= 1
        assert -1 <= float(row["spearman_step"]) <= 1
        for kind in ("noise", "shift", "distractor"):
            assert float(row[f"invariance_{kind}"]) >= 0
    with open(tmp_path / "out" / "summary.csv") as f:
        summary = list(csv.DictReader(f))
    assert len(summary) == 8 and all(s["seeds"] == "2" for s in summary)
    group = [
        float(r["heldout_accuracy"]) for r in rows if (r["variant"], r["budget"]) == ("none", "12")
    ]
    entry = next(s for s in summary if (s["variant"], s["budget"]) == ("none", "12"))
    assert math.isclose(float(entry["heldout_accuracy"]), sum(group) / 2, rel_tol=1e-9)
    assert (tmp_path / "out" / "reward_recovery.png").stat().st_size > 10_000
    tables = (tmp_path / "out" / "tables.md").read_text().splitlines()
    cells = [line for line in tables if line.startswith("| oracle |")]
    assert len(cells) == 8 + 6 + 3  # every summary entry, paired with none, labels to baseline
    acc = {(r["variant"], r["budget"], r["seed"]): float(r["heldout_accuracy"]) for r in rows}
    diff = [acc["moving", "24", s] - acc["none", "24", s] for s in "01"]
    paired = next(line for line in cells if line.startswith("| oracle | 24 | moving |"))
    assert f"| {sum(diff) / 2:+.3f} [{min(diff):+.3f}, {max(diff):+.3f}] |" in paired
    assert paired.endswith(f"| {sum(d > 0 for d in diff)} of 2 |")
    none_12 = next(line for line in cells if line.startswith("| oracle | none | 12 | 2 |"))
    assert f"| {sum(group) / 2:.3f} [" in none_12
    assert any(line.startswith("| oracle | none | 24 | ") for line in cells)  # the target
    cue_rows = [line for line in tables if line.startswith("| colour | 100% | 12 | none | 0 | 2 |")]
    clean = sum(float(r["accuracy_clean"]) for r in cued if r["variant"] == "none") / 2
    assert len(cue_rows) == 1 and f"| {clean:.3f} [" in cue_rows[0]
    again = run_study(
        tmp_path, "seeds=1", "variants=[none]", "ablations=[]", "teachers=[oracle,mistake]"
    )
    assert "collected" not in again  # the dataset came from the cache
    assert "oracle seed" not in again  # finished cells are kept, not redone
    with open(tmp_path / "out" / "results.csv") as f:
        after = list(csv.DictReader(f))
    assert after[: len(rows)] == rows
    added = {(r["teacher"], r["variant"], r["budget"], r["seed"]) for r in after[len(rows) :]}
    assert added == {("mistake", "none", "12", "0"), ("mistake", "none", "24", "0")}
    assert (tmp_path / "out" / "returns.png").stat().st_size > 5_000
    refused = run_study(tmp_path, "seeds=1", "members=2", ok=False)
    assert "another setting (members: 3 -> 2)" in refused


def test_distractor_test_alone_writes_its_rows_and_table(tmp_path):
    """``budgets=[]``: the distractor test only, every cell a row with its training rule."""
    extra = [
        "budgets=[]", "ablations=[]", "seeds=1", "distractor.budgets=[12]",
        "distractor.variants=[none,static_overlay]", "distractor.lambdas=[2]",
        "distractor.cues=[pattern]", "distractor.strengths=[0.8]", "distractor.textures=2",
        "distractor.epochs=2", "distractor.cue_modes=[label,decorrelated]",
    ]  # fmt: skip
    run_study(tmp_path, *extra)
    with open(tmp_path / "out" / "distractor.csv") as f:
        rows = list(csv.DictReader(f))
    assert [(r["cue_mode"], r["variant"], r["lambda_inv"]) for r in rows] == [
        ("label", "none", "0.0"),
        ("label", "static_overlay", "2.0"),
        ("decorrelated", "none", "0.0"),
        ("decorrelated", "static_overlay", "2.0"),
    ]
    for row in rows:
        paired = [float(row[f"accuracy_paired_{v}"]) for v in ("kept", "absent", "inverted")]
        assert all(0 <= v <= 1 for v in [*paired, float(row["flip_rate"])])
        assert (row["cue"], row["strength"], row["use_action"], row["scores"]) == (
            "pattern", "0.8", "False", "float32",
        )  # fmt: skip
        assert row["training_rule"] == (
            "stop past 0.97 training accuracy on the augmented pairs, at most 2 epochs"
        )
        assert 1 <= int(row["epochs"]) <= 2
        assert math.isclose(
            float(row["drop"]),
            float(row["accuracy_neutral"]) - float(row["accuracy_inverted"]),
            abs_tol=1e-9,
        )
    table = (tmp_path / "out" / "tables.md").read_text()
    assert "| pattern | 80% | 12 | static_overlay | 2 | 1 | " in table
    assert "| pattern (decorrelated) | 80% | 12 | static_overlay | 2 | 1 | " in table
    assert "**Per model, on paired views**" in table
    assert re.search(r"\| pattern \(decorrelated\) \| 80% \| 12 \| none \| 0 \| 0 \|", table)
    assert not (tmp_path / "out" / "results.csv").exists()
    with open(tmp_path / "out" / "no_pixel_ranker.csv") as f:
        (ranker,) = list(csv.DictReader(f))  # the held-out pairs ranked by -sum a^2
    assert 0 <= float(ranker["heldout_accuracy"]) <= 1 and int(ranker["decided_pairs"]) > 0
    again = run_study(tmp_path, *extra)  # finished cells are not redone
    assert "distractor pattern" not in again


def test_replacement_leaves_no_trace_of_the_scenery_and_keeps_the_agent():
    """``static_replace_first``: every static pixel, the first frame's too, is a bank texture's."""
    sys.path.insert(0, str(REPO / "recipes"))
    from reward_recovery import VARIANTS
    from tensordict import TensorDict

    from torchrl_pref import MotionMaskAugment
    from torchrl_pref.studies.textures import cue_families

    cue, _, _ = cue_families("pattern", 1, 16)
    for channels in (1, 3):
        frames = cue[0, :channels].expand(2, 6, channels, 16, 16).clone()
        for t in range(1, 6):
            frames[:, t, :, 4:7, t : t + 3] = 255  # an agent that moves every step
        arm = VARIANTS["static_replace_first"]
        perturbations = arm.perturbations((channels, 16, 16))
        bank = perturbations["static"][0].textures
        assert bank.shape == (64, channels, 16, 16)
        augment = MotionMaskAugment(
            perturbations=perturbations, first_frame=arm.first_frame, mask_key="mask"
        )
        out = augment(TensorDict(pixels=frames, batch_size=[2, 6]))
        aug, moving = out["pixels_aug"], out["mask"]
        for b, t, k in ((0, 0, 0), (1, 3, 1), (0, 5, 0)):
            static = ~moving[b, t].expand(channels, 16, 16)
            matches = (aug[b, t, k][static] == bank[:, static]).all(-1)
            assert matches.any(), (channels, b, t, k)  # one texture of the bank, wholly
            if t > 0:
                assert torch.equal(aug[b, t, k][~static], frames[b, t][~static])  # the agent
