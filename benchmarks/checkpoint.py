"""Bytes and seconds per checkpoint of a trajectory store: incremental against a full dump.

Run by hand: ``python benchmarks/checkpoint.py [--capacities 100000 1000000
--filled 1000 10000 100000 --added 1000 --out DIR]`` (``make bench-checkpoint``).

The store holds what the recipe's ``segment_steps`` keeps per step: an 84x84x3
uint8 frame, the action, the state, flags, the true reward, a step id (21.2 kB a
step). For each capacity and number of filled frames, side by side in one process:

* ``full``: what a checkpoint wrote before: ``Storage.dumps`` (TorchRL's tensor
  storage checkpointer: the storage at its full capacity, zeros included), then the
  checkpoint's manifest (SHA-256 of every file);
* ``first``: :class:`~torchrl_pref.RingCheckpointer` saving a ring of that many
  frames for the first time (every filled frame is new);
* ``periodic``: the checkpoint after ``--added`` more frames (what a run's
  periodic checkpoint costs);
* ``resume``: verifying and loading the ``periodic`` checkpoint back into an
  empty storage (SHA-256 of every segment, then the copy).

Bytes are what each checkpoint adds on disk (``st_blocks``), seconds wall-clock
of one call. A full dump's cost depends on the capacity only, so with
``--full-once`` it is measured once per capacity (at the largest filled count)
and reported for every row (a 1M-slot dump writes 21 GB each time).
"""

from __future__ import annotations

import argparse
import csv
import shutil
import tempfile
import time
from pathlib import Path

import torch
from tensordict import TensorDict
from torchrl.data import LazyTensorStorage

from torchrl_pref import RingCheckpointer
from torchrl_pref.data.integrity import write_manifest
from torchrl_pref.modules.precision import cpu_model

FRAME = (3, 84, 84)


def steps(first: int, n: int) -> TensorDict:
    ids = torch.arange(first, first + n)
    return TensorDict(
        {
            "pixels": (ids % 251).to(torch.uint8).view(-1, 1, 1, 1).expand(-1, *FRAME).clone(),
            "action": torch.zeros(n, 1),
            "observation": torch.zeros(n, 2),
            "is_init": torch.zeros(n, 1, dtype=torch.bool),
            ("next", "done"): torch.zeros(n, 1, dtype=torch.bool),
            "step_id": ids,
            "true_reward": torch.zeros(n),
            "goal": torch.zeros(n, dtype=torch.bool),
        },
        batch_size=[n],
    )


def fill(storage: LazyTensorStorage, first: int, n: int, capacity: int, chunk: int = 4096) -> None:
    for start in range(first, first + n, chunk):
        rows = min(chunk, first + n - start)
        storage.set(torch.arange(start, start + rows) % capacity, steps(start, rows))


def disk_bytes(path: Path) -> int:
    return sum(f.stat().st_blocks * 512 for f in path.rglob("*") if f.is_file())


def timed(fn) -> float:
    start = time.perf_counter()
    fn()
    return time.perf_counter() - start


def measure(capacity: int, filled: int, added: int, root: Path, full: bool) -> dict:
    storage = LazyTensorStorage(capacity)
    fill(storage, 0, filled, capacity)
    row = {"capacity": capacity, "filled": filled, "added": added}
    if full:
        row["full_s"] = timed(lambda: (storage.dumps(root / "full"), write_manifest(root / "full")))
        row["full_bytes"] = disk_bytes(root / "full")
        shutil.rmtree(root / "full")
    rings = RingCheckpointer(root / "segments", capacity)
    row["first_s"] = timed(lambda: rings.save(storage, filled, root / "first"))
    row["first_bytes"] = disk_bytes(root)
    fill(storage, filled, added, capacity)
    before = disk_bytes(root)
    row["periodic_s"] = timed(lambda: rings.save(storage, filled + added, root / "periodic"))
    row["periodic_bytes"] = disk_bytes(root) - before
    restored = LazyTensorStorage(capacity)
    loader = RingCheckpointer(root / "segments", capacity)
    row["resume_s"] = timed(lambda: loader.load(restored, root / "periodic"))
    assert torch.equal(
        restored.get(torch.arange(50))["pixels"], storage.get(torch.arange(50))["pixels"]
    )
    for path in root.iterdir():
        shutil.rmtree(path)
    return row


def markdown(rows: list[dict], added: int, cpu: str) -> str:
    lines = [
        "| capacity | filled frames | before: full dump + manifest | first checkpoint "
        f"| next, +{added} frames | resume (verify + load) |",
        "|---|---|---|---|---|---|",
    ]
    for r in rows:
        full = f"{r['full_bytes'] / 1e9:.2f} GB, {r['full_s']:.1f} s"
        if "full_measured_at" in r:
            full += f" (measured at {r['full_measured_at']})"
        lines.append(
            f"| {r['capacity']:,} | {r['filled']:,} | {full} | "
            f"{r['first_bytes'] / 1e9:.3f} GB, {r['first_s']:.2f} s | "
            f"{r['periodic_bytes'] / 1e6:.1f} MB, {r['periodic_s']:.2f} s | {r['resume_s']:.2f} s |"
        )
    lines.append("")
    lines.append(f"CPU: {cpu}; one torch thread; local disk.")
    return "\n".join(lines) + "\n"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--capacities", type=int, nargs="+", default=[100_000, 1_000_000])
    parser.add_argument("--filled", type=int, nargs="+", default=[1_000, 10_000, 100_000])
    parser.add_argument("--added", type=int, default=1_000)
    parser.add_argument("--full-once", action="store_true", help="one full dump per capacity")
    parser.add_argument("--out", type=Path, default=None, help="directory on the disk to measure")
    parser.add_argument("--csv", type=Path, default=None, help="write the rows here too")
    parser.add_argument("--markdown", type=Path, default=None, help="and as a markdown table")
    args = parser.parse_args()
    torch.set_num_threads(1)
    root = Path(tempfile.mkdtemp(dir=args.out))
    cpu = cpu_model()
    print(f"CPU: {cpu}; torch threads 1; files under {root}")
    rows = []
    try:
        for capacity in args.capacities:
            filled = [f for f in args.filled if f <= capacity]
            full_row = None
            for n in filled:
                full = not args.full_once or n == max(filled)
                row = measure(capacity, n, args.added, root, full)
                rows.append(row)
                if full:
                    full_row = row
            for row in rows:
                if row["capacity"] == capacity and "full_s" not in row:
                    row["full_s"], row["full_bytes"] = full_row["full_s"], full_row["full_bytes"]
                    row["full_measured_at"] = full_row["filled"]
    finally:
        shutil.rmtree(root, ignore_errors=True)
    header = (
        f"{'capacity':>9} {'filled':>7} | {'full GB':>8} {'full s':>7} | {'first GB':>8} "
        f"{'first s':>7} | {'+' + str(args.added) + ' MB':>9} {'s':>6} | {'resume s':>8}"
    )
    print(header)
    for r in rows:
        note = (
            f"  (full dump measured at {r['full_measured_at']})" if "full_measured_at" in r else ""
        )
        print(
            f"{r['capacity']:>9} {r['filled']:>7} | "
            f"{r['full_bytes'] / 1e9:8.3f} {r['full_s']:7.2f} | "
            f"{r['first_bytes'] / 1e9:8.3f} {r['first_s']:7.2f} | "
            f"{r['periodic_bytes'] / 1e6:9.1f} {r['periodic_s']:6.3f} | {r['resume_s']:8.2f}{note}"
        )
    if args.markdown:
        args.markdown.write_text(markdown(rows, args.added, cpu))
    if args.csv:
        fields = sorted({k for r in rows for k in r})
        with open(args.csv, "w", newline="") as f:
            writer = csv.DictWriter(f, fieldnames=["cpu", *fields])
            writer.writeheader()
            for r in rows:
                writer.writerow({"cpu": cpu, **r})


if __name__ == "__main__":
    main()
