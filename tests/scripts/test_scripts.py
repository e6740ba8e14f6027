"""Smoke test of the main job's script (the augmentation picture)."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[2]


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


def test_perturbations_picture():
    """In-process (the script's subprocess path is the test above): each column changed."""
    sys.path.insert(0, str(REPO / "scripts"))
    try:
        import augmentation_picture as script
    finally:
        sys.path.pop(0)
    segments = script.render_all(["mountaincar"], steps=8, size=48, seed=0)
    image = script.draw_perturbations(segments, scale=2, seed=0).astype(np.int16)
    assert image.shape == (96, 7 * 96, 3)  # frame, mask, 5 perturbations
    tiles = [image[:, k * 96 : (k + 1) * 96] for k in range(7)]
    for k in range(2, 7):  # below the labels, every perturbation changed the frame somewhere
        assert np.abs(tiles[k][24:] - tiles[0][24:]).max() > 10, k


@pytest.mark.slow  # a benchmark (run by hand, like the others); ~2 min
def test_loop_benchmark_prints_its_ratios(tmp_path):
    cmd = [sys.executable, str(REPO / "benchmarks" / "loop.py"), "--frames", "100"]
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=600, cwd=tmp_path)
    assert done.returncode == 0, done.stderr[-2000:]
    assert "PEBBLE step / plain SAC" in done.stdout
    assert "trajectory store 2" in done.stdout  # ~21 kB: one uint8 84x84 RGB frame per step


def test_backgrounds_picture(tmp_path):
    out = tmp_path / "backgrounds.png"
    cmd = [sys.executable, str(REPO / "scripts" / "backgrounds_picture.py"), "--out", str(out)]
    done = subprocess.run([*cmd, "--size", "32"], capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
    image = cv2.imread(str(out))
    assert image.shape == (2 * 32, 3 * 32, 3)  # 2 domains; frame, mask, painted
    mask = image[:32, 32:64]
    assert set(np.unique(mask)) <= {0, 255} and 0 < (mask == 255).mean() < 1


def test_render_benchmark_writes_its_ratios(tmp_path):
    out = tmp_path / "render.csv"
    cmd = [
        sys.executable,
        str(REPO / "benchmarks" / "render.py"),
        "--steps",
        "200",
        "--csv",
        str(out),
    ]
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=300, cwd=tmp_path)
    assert done.returncode == 0, done.stderr[-2000:]
    rows = out.read_text().splitlines()
    assert rows[0].startswith("renderer,size,steps_per_s,speedup") and len(rows) == 4


def load_benchmark(monkeypatch, name: str):
    """``benchmarks/<name>.py`` as a module (its sys.path insert undone after the test)."""
    import importlib.util

    monkeypatch.setattr(sys, "path", list(sys.path))
    path = REPO / "benchmarks" / f"{name}.py"
    spec = importlib.util.spec_from_file_location(f"benchmark_{name}", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.mark.parametrize(
    "auto, bf16_seconds, code",
    [
        ("bfloat16", 0.5, 0),  # a CPU with native bf16 (AMX): auto took the faster
        ("float32", 2.0, 0),  # an AVX2-only CPU: bf16 emulated, auto kept float32
        ("bfloat16", 2.0, 1),  # auto took bf16 where it is emulated: the check fails
        ("float32", 0.5, 1),  # auto left a 2x faster bf16 unused: the check fails
    ],
)
def test_the_precision_check_fails_where_auto_picked_the_slower(
    monkeypatch, capsys, auto, bf16_seconds, code
):
    """``make check-precision`` (CI) on either kind of CPU, forced: what auto chose and the
    two precisions' training times are the machine's; the exit code says whether the pick
    ran within 1.5x of the other."""
    bench = load_benchmark(monkeypatch, "reward")

    class Chosen(bench.RewardEnsemble):
        def compute_precision(self, device=None):
            return auto if self.precision == "auto" else self.precision

    seconds = {"float32": 1.0, "bfloat16": bf16_seconds}
    monkeypatch.setattr(bench, "RewardEnsemble", Chosen)
    monkeypatch.setattr(bench, "train_step_fn", lambda ensemble, data, augment=None: ensemble)

    def timed(fn, repeats):  # a training step's seconds in its ensemble's precision
        return seconds[fn.compute_precision()] if isinstance(fn, Chosen) else 1.0

    monkeypatch.setattr(bench, "timed", timed)
    monkeypatch.setattr(sys, "argv", ["reward.py", "--quick", "--check"])
    assert bench.main() == code
    out = capsys.readouterr().out
    assert f"auto (chose {auto})" in out and f"auto chose {auto}" in out
    assert ("FAIL: auto's pick" in out) == bool(code)


def test_random_policy_returns(tmp_path):
    out = tmp_path / "random.csv"
    cmd = [sys.executable, str(REPO / "scripts" / "random_policy_returns.py"), "mountaincar"]
    cmd += ["--episodes", "2", "--csv", str(out)]
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=300, cwd=REPO)
    assert done.returncode == 0, done.stderr[-2000:]
    assert "mountaincar: random policy, 2 episodes, IQM" in done.stdout
    rows = out.read_text().splitlines()
    assert rows[0] == "domain,episode,return,start_upright" and len(rows) == 3
    assert rows[1].endswith(",")  # MountainCar has no uprightness
    seeded = tmp_path / "seeded.csv"
    cmd += ["--eval-seed", "3", "--repeats", "2", "--csv", str(seeded)]
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=300, cwd=REPO)
    assert done.returncode == 0, done.stderr[-2000:]
    rows = [line.split(",") for line in seeded.read_text().splitlines()[1:]]
    assert len(rows) == 4 and rows[0][2] != rows[1][2]  # two starts, played twice


def test_the_phase_table_puts_each_sample_in_its_first_phase(monkeypatch, tmp_path, capsys):
    """py-spy's raw lines (``stack count``) summed per phase, most specific marker first:
    the augmentation called inside reward training counts as augmentation."""
    phases = load_benchmark(monkeypatch, "phases")
    profile = tmp_path / "run.pyspy.txt"
    profile.write_text(
        "main;RewardTrainer.train (t.py:1);MotionMaskAugment.forward (m.py:2) 30\n"
        "main;RewardTrainer.train (t.py:1) 50\n"
        "main;sac_update (pebble_aug.py:9) 100\n"
        "main;something else (x.py:1) 20\n"
    )
    seconds = phases.phase_seconds(profile, rate=10)
    assert seconds == {
        "augmentation": 3.0,
        "reward training": 5.0,
        "SAC update": 10.0,
        "start-up and the rest": 2.0,
    }
    summary = tmp_path / "summary.yaml"
    summary.write_text("frames: 1000\nwall_s: 20.0\n")
    phases.print_table(profile, 10, summary, tmp_path / "phases.csv")
    out = capsys.readouterr().out
    rows = (tmp_path / "phases.csv").read_text().splitlines()
    assert rows[0] == "phase,seconds,share" and "SAC update,10.0,0.5" in rows
    assert "1000 frames in 20.0 s by the run's clock: 50.0 frames/s" in out
    assert re.search(r"SAC update +10\.0 +50\.0% +100\b", out), out  # 1000 frames / 10 s
    assert "cpu_capability" in out and "native bf16" in out
