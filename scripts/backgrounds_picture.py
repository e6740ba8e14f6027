"""docs/img/backgrounds.png: frame, scenery mask and a texture behind the agent, per MuJoCo domain.

Run: ``python scripts/backgrounds_picture.py --out docs/img/backgrounds.png``.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import cv2
import numpy as np
import torch

from torchrl_pref.envs import make_env
from torchrl_pref.envs.scenery import rollout_with_background
from torchrl_pref.studies.textures import composite, textures


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("docs/img/backgrounds.png"))
    parser.add_argument("--size", type=int, default=96)
    args = parser.parse_args()
    torch.manual_seed(0)
    rows = []
    for i, domain in enumerate(("quadruped_walk", "sweep_into")):
        env = make_env(domain, seed=0, size=args.size)
        rollout = rollout_with_background(env, env.rand_action, 30)
        env.close()
        frame, mask = rollout["next", "pixels"][-1], rollout["next", "background"][-1]
        painted = composite(frame, mask, textures(1, args.size, seed=3 + i)[0])
        mask_rgb = mask.expand(3, -1, -1).to(torch.uint8) * 255
        rows.append(torch.cat([frame, mask_rgb, painted], dim=-1))
    picture = torch.cat(rows, dim=-2).permute(1, 2, 0).numpy()
    args.out.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(args.out), np.ascontiguousarray(picture[..., ::-1]))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
