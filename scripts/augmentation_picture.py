"""Render real frames from the paper's three domains and draw MotionMaskAugment on them.

Writes a PNG grid: one row per domain (MountainCarContinuous-v0, dm_control
quadruped-walk, Meta-World sweep-into-v3), columns = previous frame, frame,
motion mask, then one augmented copy per sigma for ``region="moving"`` (the
paper's equation) and for ``region="static"`` (its prose). With
``--perturbations``, the columns are the static-region perturbations beyond the
paper instead: blur, colour jitter, blur + jitter, overlay of textures.

Usage::

    python scripts/augmentation_picture.py --out docs/img/augmentation.png
    python scripts/augmentation_picture.py --perturbations --out docs/img/perturbations.png
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import cv2
import numpy as np
import torch
from tensordict import TensorDict

from torchrl_pref import MotionMaskAugment
from torchrl_pref.envs import DOMAINS, make_env
from torchrl_pref.studies.textures import textures
from torchrl_pref.transforms.perturbations import ColourJitter, GaussianBlur, RandomOverlay

TITLES = {
    "mountaincar": "mountaincar",
    "quadruped_walk": "quadruped-walk",
    "sweep_into": "sweep-into",
}


def render_segment(domain: str, steps: int, size: int, seed: int) -> np.ndarray:
    """Frames ``[steps, size, size, 3]`` uint8 of one episode under random actions."""
    env = make_env(domain, seed=seed, size=size)
    gen = torch.Generator().manual_seed(seed)
    low, high = env.action_spec.space.low, env.action_spec.space.high

    def policy(td):
        if domain == "mountaincar":  # mostly full throttle, so the car moves visibly
            push = 1.0 if torch.rand((), generator=gen) < 0.8 else -1.0
            return td.set("action", torch.full_like(low, push))
        return td.set("action", low + (high - low) * torch.rand(low.shape, generator=gen))

    rollout = env.rollout(steps, policy=policy)
    env.close()
    return rollout["pixels"].permute(0, 2, 3, 1).numpy()


def render_all(domains, steps: int, size: int, seed: int) -> dict[str, np.ndarray]:
    return {domain: render_segment(domain, steps, size, seed) for domain in domains}


def label(tile: np.ndarray, text: str) -> np.ndarray:
    out = tile.copy()
    cv2.putText(out, text, (4, 14), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 3, cv2.LINE_AA)
    cv2.putText(out, text, (4, 14), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (255, 255, 255), 1, cv2.LINE_AA)
    return out


def draw_grid(segments: dict[str, np.ndarray], sigmas, scale: int) -> np.ndarray:
    rows = []
    for domain, frames in segments.items():
        chw = torch.from_numpy(frames).permute(0, 3, 1, 2).unsqueeze(0)  # [1, T, C, H, W]
        td = TensorDict(pixels=chw, batch_size=chw.shape[:2])
        moving = MotionMaskAugment(sigmas=sigmas, mask_key="mask")(td.clone())
        static = MotionMaskAugment(sigmas=sigmas, region="static")(td.clone())
        motion = moving["mask"][0, :, 0].flatten(1).float().mean(1)
        t = int(motion.argmax())  # the step with the most motion
        tiles = [
            (frames[t - 1], f"{TITLES[domain]} t-1"),
            (frames[t], "t"),
            (np.repeat(moving["mask"][0, t, 0].numpy()[..., None] * 255, 3, -1), "mask M"),
        ]
        for k, sigma in enumerate(sigmas):
            tiles.append(
                (moving["pixels_aug"][0, t, k].permute(1, 2, 0).numpy(), f"moving s={sigma:g}")
            )
        for k, sigma in enumerate(sigmas):
            tiles.append(
                (static["pixels_aug"][0, t, k].permute(1, 2, 0).numpy(), f"static s={sigma:g}")
            )
        rows.append(np.concatenate([tile(img, text, scale) for img, text in tiles], axis=1))
    return np.concatenate(rows, axis=0)


def perturbation_columns(size: int) -> list[tuple[str, dict]]:
    """(title, perturbations) of each column of the ``--perturbations`` picture."""
    bank = textures(8, size, seed=5)
    return [
        ("static blur s=2", {"static": [GaussianBlur()]}),
        ("static jitter", {"static": [ColourJitter()]}),
        ("static blur+jitter", {"static": [GaussianBlur(), ColourJitter()]}),
        ("static overlay a=.5", {"static": [RandomOverlay(alpha=0.5, textures=bank)]}),
        ("moving overlay a=1", {"moving": [RandomOverlay(alpha=1.0, textures=bank)]}),
    ]


def draw_perturbations(segments: dict[str, np.ndarray], scale: int, seed: int) -> np.ndarray:
    """Rows: domains; columns: frame, mask, then each of :func:`perturbation_columns`."""
    rows = []
    for domain, frames in segments.items():
        chw = torch.from_numpy(frames).permute(0, 3, 1, 2).unsqueeze(0)  # [1, T, C, H, W]
        td = TensorDict(pixels=chw, batch_size=chw.shape[:2])
        mask = MotionMaskAugment(mask_key="mask")(td.clone())["mask"][0, :, 0]
        t = int(mask.flatten(1).float().mean(1).argmax())
        tiles = [
            (frames[t], f"{TITLES[domain]} t"),
            (np.repeat(mask[t].numpy()[..., None] * 255, 3, -1), "mask M"),
        ]
        for title, chains in perturbation_columns(frames.shape[1]):
            torch.manual_seed(seed)
            aug = MotionMaskAugment(sigmas=(2.0,), perturbations=chains)
            tiles.append((aug(td.clone())["pixels_aug"][0, t, 0].permute(1, 2, 0).numpy(), title))
        rows.append(np.concatenate([tile(img, text, scale) for img, text in tiles], axis=1))
    return np.concatenate(rows, axis=0)


def tile(img: np.ndarray, text: str, scale: int) -> np.ndarray:
    big = cv2.resize(
        np.ascontiguousarray(img).astype(np.uint8),
        None,
        fx=scale,
        fy=scale,
        interpolation=cv2.INTER_NEAREST,
    )
    return label(big, text)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("docs/img/augmentation.png"))
    parser.add_argument("--sigmas", type=float, nargs="+", default=[1.0, 2.0, 3.0])
    parser.add_argument("--steps", type=int, default=40)
    parser.add_argument("--size", type=int, default=84)
    parser.add_argument("--scale", type=int, default=2, help="nearest-neighbour upscaling")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--domains", nargs="+", default=list(DOMAINS), choices=DOMAINS)
    parser.add_argument(
        "--perturbations", action="store_true", help="the static-region perturbations instead"
    )
    args = parser.parse_args()

    start = time.perf_counter()
    segments = render_all(args.domains, args.steps, args.size, args.seed)
    if args.perturbations:
        grid = draw_perturbations(segments, args.scale, args.seed)
    else:
        grid = draw_grid(segments, args.sigmas, args.scale)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(args.out), cv2.cvtColor(grid, cv2.COLOR_RGB2BGR))
    print(
        f"wrote {args.out} ({grid.shape[1]}x{grid.shape[0]} px, domains {args.domains}, "
        f"sigmas {args.sigmas}) in {time.perf_counter() - start:.1f} s"
    )


if __name__ == "__main__":
    main()
