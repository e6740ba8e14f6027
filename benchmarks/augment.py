"""Augmented frames/s of MotionMaskAugment against a per-frame OpenCV loop.

Run by hand: ``python benchmarks/augment.py [--batch 32 --steps 50 --repeats 5]``.

One output frame is one (frame, sigma) copy. Side by side in one process, on
segments ``[B, T, 3, 84, 84]`` and sigmas {1, 2, 3}:

* ``MotionMaskAugment`` with its default CPU backend (fused Numba kernel) and
  with ``backend="torch"``;
* ``cv2 loop``: what one would write with OpenCV, frame by frame: the mask with
  NumPy, ``cv2.GaussianBlur`` per sigma (reflect-101) and ``np.where``;
* ``cv2 blur only``: the same loop without mask and compose (a lower bound on
  any per-frame OpenCV implementation);
* ``bandwidth bound``: cloning a tensor the size of the output (one read, one
  write per output element).

Two kinds of frames: ``mountaincar`` (real MountainCarContinuous renders,
resized to 84x84 with OpenCV, random actions: the car moves, the hills do not)
and ``noise`` (uniform noise with every pixel changing between frames, the worst
case for the fused kernel, which skips rows with nothing to blur).
"""

from __future__ import annotations

import argparse
import math
import os
import statistics
import time
from collections.abc import Callable

import cv2
import numpy as np
import torch
from tensordict import TensorDict

from torchrl_pref import MotionMaskAugment


def best_time(fn: Callable[[], object], repeats: int) -> tuple[float, float]:
    fn()
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return min(times), statistics.median(times)


def cv2_loop(frames: np.ndarray, sigmas, blur_only: bool = False) -> np.ndarray:
    """Per-frame OpenCV augmentation of segments ``[B, T, C, H, W]``."""
    batch, steps = frames.shape[:2]
    out = np.empty((batch, steps, len(sigmas), *frames.shape[2:]), frames.dtype)
    sizes = [2 * math.ceil(3 * s) + 1 for s in sigmas]
    for b in range(batch):
        for t in range(steps):
            hwc = np.ascontiguousarray(frames[b, t].transpose(1, 2, 0))
            if not blur_only:
                if t == 0:
                    mask = np.zeros(hwc.shape[:2], bool)
                else:
                    mask = (frames[b, t] != frames[b, t - 1]).any(0)
            for k, (sigma, size) in enumerate(zip(sigmas, sizes, strict=True)):
                blurred = cv2.GaussianBlur(
                    hwc, (size, size), sigma, borderType=cv2.BORDER_REFLECT_101
                )
                if blur_only:
                    out[b, t, k] = blurred.transpose(2, 0, 1)
                else:
                    out[b, t, k] = np.where(mask, blurred.transpose(2, 0, 1), frames[b, t])
    return out


def mountaincar_segments(batch: int, steps: int, size: int, seed: int = 0) -> torch.Tensor:
    """Real frames ``[batch, steps, 3, size, size]`` uint8 from MountainCarContinuous-v0."""
    os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
    import gymnasium as gym

    env = gym.make("MountainCarContinuous-v0", render_mode="rgb_array")
    rng = np.random.default_rng(seed)
    segments = np.empty((batch, steps, size, size, 3), np.uint8)
    for b in range(batch):
        env.reset(seed=seed + b)
        for t in range(steps):
            frame = env.render()
            segments[b, t] = cv2.resize(frame, (size, size), interpolation=cv2.INTER_AREA)
            env.step(rng.uniform(-1, 1, size=(1,)).astype(np.float32))
    env.close()
    return torch.from_numpy(segments).permute(0, 1, 4, 2, 3).contiguous()


def noise_segments(batch: int, steps: int, size: int, seed: int = 0) -> torch.Tensor:
    gen = torch.Generator().manual_seed(seed)
    return torch.randint(0, 256, (batch, steps, 3, size, size), generator=gen, dtype=torch.uint8)


def measure(frames: torch.Tensor, sigmas, repeats: int, n_out: int) -> dict:
    """Best and median output frames/s of each method on ``frames [B, T, C, H, W]``."""
    shape = frames.shape
    td = TensorDict(pixels=frames, batch_size=shape[:2])
    np_frames = frames.numpy()
    fused = MotionMaskAugment(sigmas=sigmas)
    torch_backend = MotionMaskAugment(sigmas=sigmas, backend="torch")
    out_like = frames.unsqueeze(2).expand(*shape[:2], len(sigmas), *shape[2:]).contiguous()
    rows = {
        "MotionMaskAugment": lambda: fused(td.clone(False)),
        "MotionMaskAugment/torch": lambda: torch_backend(td.clone(False)),
        "cv2 loop": lambda: cv2_loop(np_frames, sigmas),
        "cv2 blur only": lambda: cv2_loop(np_frames, sigmas, blur_only=True),
        "bandwidth bound": lambda: out_like.clone(),
    }
    rates = {}
    for name, fn in rows.items():
        best, median = best_time(fn, repeats)
        rates[name] = (n_out / best, n_out / median)
    return rates


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batch", type=int, default=32)
    parser.add_argument("--steps", type=int, default=50)
    parser.add_argument("--size", type=int, default=84)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument(
        "--data", nargs="+", default=["mountaincar", "noise"], choices=["mountaincar", "noise"]
    )
    args = parser.parse_args()

    sigmas = (1.0, 2.0, 3.0)
    shape = (args.batch, args.steps, 3, args.size, args.size)
    n_out = args.batch * args.steps * len(sigmas)
    print(
        f"segments {list(shape)}, sigmas {sigmas}: {n_out} output frames per call; "
        f"torch threads {torch.get_num_threads()}, cv2 threads {cv2.getNumThreads()}"
    )
    sources = {"mountaincar": mountaincar_segments, "noise": noise_segments}
    cases = [(data, dtype) for data in args.data for dtype in (torch.float32, torch.uint8)]
    frames_by_data = {data: sources[data](*shape[:2], args.size) for data in args.data}
    print(
        f"{'frames':12s} {'dtype':8s} {'method':24s} {'frames/s':>10s} {'median':>10s} "
        f"{'vs cv2 loop':>12s}"
    )
    for data, dtype in cases:
        frames = frames_by_data[data].to(dtype)
        moving = (frames[:, 1:] != frames[:, :-1]).any(2).float().mean().item()
        rates = measure(frames, sigmas, args.repeats, n_out)
        for name, (best_rate, median_rate) in rates.items():
            ratio = best_rate / rates["cv2 loop"][0]
            print(
                f"{data:12s} {str(dtype).split('.')[-1]:8s} {name:24s} {best_rate:10.0f} "
                f"{median_rate:10.0f} {ratio:11.2f}x"
            )
        ours = rates["MotionMaskAugment"][0]
        print(
            f"{'':21s} moving pixels {moving:.1%}; ratios: "
            f"{ours / rates['cv2 loop'][0]:.2f}x the cv2 loop, "
            f"{ours / rates['cv2 blur only'][0]:.2f}x cv2 blur alone, "
            f"{ours / rates['bandwidth bound'][0]:.2f} of the bandwidth bound"
        )


if __name__ == "__main__":
    main()
