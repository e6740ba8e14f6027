"""Smoke test of the main job's script (the augmentation picture)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import cv2

REPO = Path(__file__).resolve().parents[1]


def test_augmentation_picture(tmp_path):
    out = tmp_path / "picture.png"
    cmd = [sys.executable, str(REPO / "scripts" / "augmentation_picture.py"), "--out", str(out)]
    cmd += ["--domains", "mountaincar", "sweep_into", "--steps", "8", "--sigmas", "1", "2"]
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=300, cwd=REPO)
    assert done.returncode == 0, done.stderr[-2000:]
    image = cv2.imread(str(out))
    # 2 domains x 84 px x scale 2 high; 3 tiles + 2 sigmas x 2 regions wide
    assert image.shape == (2 * 84 * 2, 7 * 84 * 2, 3)
    assert image.std() > 10


def test_loop_benchmark_prints_its_ratios(tmp_path):
    cmd = [sys.executable, str(REPO / "benchmarks" / "loop.py"), "--frames", "100"]
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=600, cwd=tmp_path)
    assert done.returncode == 0, done.stderr[-2000:]
    assert "PEBBLE step / plain SAC" in done.stdout
    assert "trajectory store 2" in done.stdout  # ~21 kB: one uint8 84x84 RGB frame per step
