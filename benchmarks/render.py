"""MountainCar env steps/s with gymnasium's pygame frames against frames drawn at size.

Run: ``make bench-render`` (``python benchmarks/render.py --csv docs/data/render_bench.csv``).

Side by side in one process, one torch thread, random actions: ``make_env("mountaincar",
size, grayscale=True)`` with ``fast_render=False`` (pygame draws 400x600, OpenCV shrinks
it) and ``fast_render=True`` (``torchrl_pref.envs.mountaincar_render`` draws at ``size``),
and the state-only env (``pixels=False``: what no frame costs). Also the two renderers'
frames at the same states: mean and largest absolute difference in grey levels.
"""

from __future__ import annotations

import argparse
import csv
import os
import time
from pathlib import Path

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")

import numpy as np
import torch

from torchrl_pref.envs import make_env
from torchrl_pref.envs.mountaincar_render import draw_mountaincar
from torchrl_pref.modules.precision import cpu_model
from torchrl_pref.transforms.frames import PrepareFrames


def steps_per_second(env, steps: int) -> float:
    td = env.reset()
    start = time.perf_counter()
    for _ in range(steps):
        td = env.rand_step(td)
        td = env.reset() if td["next", "done"].item() else td["next"]
    return steps / (time.perf_counter() - start)


def frame_difference(size: int, states: int, seed: int = 0) -> tuple[float, float]:
    """Mean and max |pygame - drawn| grey level over the frames of ``states`` random positions."""
    import gymnasium as gym

    prepare = PrepareFrames(size=size, grayscale=True)
    env = gym.make("MountainCarContinuous-v0", render_mode="rgb_array")
    env.reset(seed=seed)
    diffs = []
    for position in np.random.default_rng(seed).uniform(-1.2, 0.6, states):
        env.unwrapped.state = np.array([position, 0.0])
        pygame_frame = prepare._prepare(env.render()).astype(np.float64)
        drawn = prepare._prepare(draw_mountaincar(position, size)).astype(np.float64)
        diffs.append(np.abs(pygame_frame - drawn))
    env.close()
    return float(np.mean(diffs)), float(np.max(diffs))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--size", type=int, default=48)
    parser.add_argument("--steps", type=int, default=3000)
    parser.add_argument("--csv", type=Path, default=None)
    args = parser.parse_args()
    torch.set_num_threads(1)
    arms = {
        "pygame 400x600, resized": dict(fast_render=False),
        f"drawn at {args.size}x{args.size}": dict(fast_render=True),
        "state only (no frame)": dict(pixels=False),
    }
    rates = {}
    for name, kwargs in arms.items():
        env = make_env("mountaincar", 0, args.size, grayscale=True, **kwargs)
        rates[name] = steps_per_second(env, args.steps)
        env.close()
    mean_diff, max_diff = frame_difference(args.size, 200)
    cpu = cpu_model()
    base = rates["pygame 400x600, resized"]
    rows = [
        {
            "renderer": name,
            "size": args.size,
            "steps_per_s": round(rate, 1),
            "speedup": round(rate / base, 2),
            "cpu": cpu,
        }
        for name, rate in rates.items()
    ]
    print(f"{cpu}, one thread, {args.steps} random steps each")
    for row in rows:
        print(f"{row['renderer']:>26}: {row['steps_per_s']:8.1f} steps/s  ({row['speedup']:.2f}x)")
    print(
        f"frames, drawn vs pygame over 200 positions: mean |diff| {mean_diff:.2f}, "
        f"max {max_diff:.0f} grey levels"
    )
    if args.csv:
        with open(args.csv, "w", newline="") as f:
            writer = csv.DictWriter(f, [*rows[0], "mean_abs_diff", "max_abs_diff"])
            writer.writeheader()
            for row in rows:
                writer.writerow(
                    {**row, "mean_abs_diff": round(mean_diff, 3), "max_abs_diff": max_diff}
                )


if __name__ == "__main__":
    main()
