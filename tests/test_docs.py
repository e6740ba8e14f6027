"""The documentation's runnable examples run."""

from __future__ import annotations

import os
import re
import subprocess
import sys

from .test_recipe import REPO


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
