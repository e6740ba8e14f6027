"""The documentation's runnable examples run."""

from __future__ import annotations

import os
import re
import subprocess
import sys

import pytest

from tests.recipes.test_pebble_aug import REPO


def run_example(example: str, tmp_path) -> subprocess.CompletedProcess:
    """A page's example in a fresh interpreter; its temporary files go to ``tmp_path``."""
    env = {**os.environ, "TMPDIR": str(tmp_path)}
    return subprocess.run(
        [sys.executable, "-c", example],
        capture_output=True, text=True, timeout=600, cwd=tmp_path, env=env,
    )  # fmt: skip


def python_blocks(page: str) -> list[str]:
    return re.findall(r"```python\n(.*?)```", (REPO / "docs" / page).read_text(), re.S)


def test_a_round_in_your_own_loop_runs(tmp_path):
    example = python_blocks("reward_learning.md")[0]
    assert "PreferenceRound" in example and "Collector" in example
    done = run_example(example, tmp_path)
    assert done.returncode == 0, done.stderr[-3000:]
    lines = [line.split() for line in done.stdout.strip().splitlines()[-2:]]
    assert [int(labelled) for labelled, _ in lines] == [10, 20]  # two rounds of 10, oracle


def test_a_learned_reward_drives_a_plain_torchrl_collector(tmp_path):
    example = next(b for b in python_blocks("reward_learning.md") if "LearnedReward" in b)
    done = run_example(example, tmp_path)
    assert done.returncode == 0, done.stderr[-3000:]
    shapes = [line.split(")")[0] + ")" for line in done.stdout.strip().splitlines()[-2:]]
    assert shapes == ["(200, 1)", "(200, 1)"]


def test_every_public_name_has_a_runnable_example():
    """Its docstring has an ``Examples:`` block (the doctests run them)."""
    import inspect

    import torchrl_pref

    names = [n for n in torchrl_pref.__all__ if not n.startswith("__")]
    lacking = [n for n in names if ">>>" not in (inspect.getdoc(getattr(torchrl_pref, n)) or "")]
    assert not lacking, lacking


def test_every_image_under_docs_is_shown_somewhere():
    pages = "".join(p.read_text() for p in (REPO / "docs").rglob("*.md"))
    pages += (REPO / "README.md").read_text()
    unused = [p.name for p in (REPO / "docs" / "img").iterdir() if p.name not in pages]
    assert not unused, unused


@pytest.mark.parametrize("domain", ["mountaincar", "sweep_into", "quadruped_walk"])
def test_the_distractor_table_is_the_csv_s_iqms(domain):
    """Every cell of docs/data/distractor_<domain>_tables.md is its runs' IQM (rliable's:
    the 25%-trimmed mean over seeds), recomputed from docs/data/distractor_<domain>.csv."""
    import csv

    from scipy.stats import trim_mean

    data = REPO / "docs" / "data"
    with open(data / f"distractor_{domain}.csv") as f:
        runs = list(csv.DictReader(f))
    views = ["clean", "consistent", "neutral", "inverted"]
    rows = [
        line.split("|")[1:-1]
        for line in (data / f"distractor_{domain}_tables.md").read_text().splitlines()
        if line.startswith("| colour") or line.startswith("| pattern")
    ]

    def key(r: dict) -> tuple:
        return (
            r["cue"],
            f"{float(r['strength']):.0%}",
            r["budget"],
            r["variant"],
            f"{float(r['lambda_inv']):g}",
        )

    assert len(rows) == len({key(r) for r in runs})
    for cells in rows:
        cue, strength, budget, variant, lam, seeds = (c.strip() for c in cells[:6])
        group = [r for r in runs if key(r) == (cue, strength, budget, variant, lam)]
        assert len(group) == int(seeds) == 5, cells
        for view, cell in zip(views, cells[7:11], strict=True):
            iqm = trim_mean([float(r[f"accuracy_{view}"]) for r in group], 0.25)
            assert float(cell.split("[")[0]) == pytest.approx(iqm, abs=6e-4), (cells[:6], view)


def test_the_perturbations_example_runs(tmp_path):
    example = next(b for b in python_blocks("augmentation.md") if "perturbations=" in b)
    check = example + (
        "\nimport torch\nfrom tensordict import TensorDict\n"
        "frames = torch.randint(0, 256, (2, 5, 3, 16, 16), dtype=torch.uint8)\n"
        "out = aug(TensorDict(pixels=frames, batch_size=[2, 5]))['pixels_aug']\n"
        "print(tuple(out.shape), bool((out[:, 0] != frames[:, 0, None]).any()))\n"
    )
    done = run_example(check, tmp_path)
    assert done.returncode == 0, done.stderr[-3000:]
    assert done.stdout.strip().splitlines()[-1] == "(2, 5, 2, 3, 16, 16) True"  # s_0 perturbed too


def test_the_readme_s_links_work_on_the_package_index():
    """The README is the package's long description: on PyPI a relative link is broken.
    Every link is absolute, and each into this repository names a file that exists."""
    import re

    blob = "https://github.com/torchrl-pref/torchrl_pref/blob/main/"
    raw = "https://raw.githubusercontent.com/torchrl-pref/torchrl_pref/main/"
    links = re.findall(r"\]\(([^)\s]+)\)", (REPO / "README.md").read_text())
    assert links
    relative = [link for link in links if not link.startswith(("https://", "http://"))]
    assert not relative, relative
    ours = [link for link in links if link.startswith((blob, raw))]
    missing = [
        link
        for link in ours
        if not (REPO / link.removeprefix(blob).removeprefix(raw).split("#")[0]).exists()
    ]
    assert not missing, missing
