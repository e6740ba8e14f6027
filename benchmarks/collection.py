"""Collection frames/s on pixels with 1 or N environments (ParallelEnv, Ray), side by side.

Run: ``make bench-collection`` (writes ``docs/data/collection_bench.csv``).

For each domain, random actions through TorchRL's ``Collector`` (the recipe's collector
class) on ``make_env(domain, size)`` pixels: one env in the main process, then
``ParallelEnv`` with N workers (``collector.num_workers=N`` in the recipe), then with
``--backends local ray`` N remote collectors of TorchRL's ``RayCollector`` on a local Ray
instance (``collector.backend=ray``). Each setting collects ``--frames`` after one warm-up
batch (worker start-up, first renders). Mesa's ``LP_NUM_THREADS``, when set, is recorded.
"""

from __future__ import annotations

import argparse
import csv
import os
import sys
import time
from functools import partial
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import torch
from omegaconf import OmegaConf
from torchrl.collectors import Collector
from torchrl.envs import ParallelEnv

from torchrl_pref.envs import make_env
from torchrl_pref.modules.precision import cpu_model

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "recipes"))

from utils import make_environment, make_ray_collector, make_sac_agent  # noqa: E402


def frames_per_second(env, frames: int, frames_per_batch: int) -> float:
    collector = Collector(env, None, frames_per_batch=frames_per_batch, total_frames=-1)
    return timed(collector, frames)


def ray_frames_per_second(domain: str, workers: int, size: int, frames: int, fpb: int) -> float:
    """The recipe's own Ray collector (``make_ray_collector``), random actions throughout."""
    cfg = OmegaConf.load(REPO / "recipes" / "config" / "pebble_aug.yaml")
    overrides = {
        "env.domain": domain, "env.size": size, "collector.num_workers": workers,
        "collector.frames_per_batch": fpb, "collector.ray.init.num_cpus": workers,
        "collector.random_action_repeat": 1,
    }  # fmt: skip
    for key, value in overrides.items():
        OmegaConf.update(cfg, key, value)
    env = make_environment(cfg)
    policy = make_sac_agent(cfg, env)[0]
    total = frames + 2 * fpb
    collector = make_ray_collector(cfg, env, policy, total_frames=total, random_frames=total)
    env.close()
    return timed(collector, frames)


def timed(collector, frames: int) -> float:
    iterator = iter(collector)
    next(iterator)  # warm-up: worker start-up and first renders
    start, collected = time.perf_counter(), 0
    while collected < frames:
        collected += next(iterator).numel()
    rate = collected / (time.perf_counter() - start)
    collector.shutdown()
    return rate


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--domains", nargs="+", default=["quadruped_walk", "sweep_into"])
    parser.add_argument("--workers", nargs="+", type=int, default=[1, 2])
    parser.add_argument("--backends", nargs="+", default=["local"], choices=["local", "ray"])
    parser.add_argument("--size", type=int, default=84)
    parser.add_argument("--frames", type=int, default=2000)
    parser.add_argument("--csv", type=Path, default=None)
    parser.add_argument("--markdown", type=Path, default=None, help="the table for the docs")
    args = parser.parse_args()
    torch.set_num_threads(1)
    rows, cpu = [], cpu_model()
    lp_threads = os.environ.get("LP_NUM_THREADS", "default")
    settings = [(backend, workers) for backend in args.backends for workers in args.workers]
    for domain in args.domains:
        base = None
        for backend, workers in settings:
            maker = partial(make_env, domain, size=args.size)
            makers = [partial(maker, seed=i) for i in range(workers)]
            if backend == "ray":
                rate = ray_frames_per_second(domain, workers, args.size, args.frames, 200)
            elif workers == 1:
                rate = frames_per_second(maker(seed=0), args.frames, frames_per_batch=200)
            else:
                env = ParallelEnv(workers, makers)
                rate = frames_per_second(env, args.frames, frames_per_batch=200)
            base = base or rate
            rows.append(
                {"domain": domain, "backend": backend, "workers": workers, "size": args.size,
                 "frames_per_s": round(rate, 1), "speedup": round(rate / base, 2),
                 "lp_num_threads": lp_threads, "cpu": cpu}
            )  # fmt: skip
            print(
                f"{domain:>15} {backend:>5} workers {workers}: {rate:7.1f} frames/s "
                f"({rate / base:.2f}x)"
            )
    if args.csv:
        with open(args.csv, "w", newline="") as f:
            writer = csv.DictWriter(f, list(rows[0]))
            writer.writeheader()
            writer.writerows(rows)
    if args.markdown:
        lines = ["| domain | collector | envs | frames/s | vs one env |", "|---|---|---|---|---|"]
        lines += [
            f"| {r['domain']} | {r['backend']} | {r['workers']} | {r['frames_per_s']:.1f} "
            f"| {r['speedup']:.2f}x |"
            for r in rows
        ]
        lines.append(
            f"\n{args.size}x{args.size} RGB, one torch thread per process, Mesa's "
            f"LP_NUM_THREADS {lp_threads}, {cpu}."
        )
        args.markdown.write_text("\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
