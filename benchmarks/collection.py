"""Collection frames/s on pixels with 1 or N environments (TorchRL's ParallelEnv), side by side.

Run: ``make bench-collection`` (writes ``docs/data/collection_bench.csv``).

For each domain, random actions through TorchRL's ``Collector`` (the recipe's collector
class) on ``make_env(domain, size)`` pixels: one env in the main process, then
``ParallelEnv`` with N workers (``collector.num_workers=N`` in the recipe). Each
setting collects ``--frames`` after one warm-up batch (worker start-up, first renders).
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
from torchrl.collectors import Collector
from torchrl.envs import ParallelEnv

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "recipes"))

from utils import cpu_model

from torchrl_pref.envs import make_env


def frames_per_second(env, frames: int, frames_per_batch: int) -> float:
    collector = Collector(env, None, frames_per_batch=frames_per_batch, total_frames=-1)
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
    parser.add_argument("--size", type=int, default=84)
    parser.add_argument("--frames", type=int, default=2000)
    parser.add_argument("--csv", type=Path, default=None)
    parser.add_argument("--markdown", type=Path, default=None, help="the table for the docs")
    args = parser.parse_args()
    torch.set_num_threads(1)
    rows, cpu = [], cpu_model()
    for domain in args.domains:
        base = None
        for workers in args.workers:
            maker = partial(make_env, domain, size=args.size)
            if workers == 1:
                env = maker(seed=0)
            else:
                env = ParallelEnv(workers, [partial(maker, seed=i) for i in range(workers)])
            rate = frames_per_second(env, args.frames, frames_per_batch=200)
            base = base or rate
            rows.append(
                {"domain": domain, "workers": workers, "size": args.size,
                 "frames_per_s": round(rate, 1), "speedup": round(rate / base, 2), "cpu": cpu}
            )  # fmt: skip
            print(f"{domain:>15} workers {workers}: {rate:7.1f} frames/s ({rate / base:.2f}x)")
    if args.csv:
        with open(args.csv, "w", newline="") as f:
            writer = csv.DictWriter(f, list(rows[0]))
            writer.writeheader()
            writer.writerows(rows)
    if args.markdown:
        lines = ["| domain | envs | frames/s | vs one env |", "|---|---|---|---|"]
        lines += [
            f"| {r['domain']} | {r['workers']} | {r['frames_per_s']:.1f} | {r['speedup']:.2f}x |"
            for r in rows
        ]
        lines.append(f"\n{args.size}x{args.size} RGB, one thread per process, {cpu}.")
        args.markdown.write_text("\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
