"""What ``reward.precision=auto`` measures and chooses, and whether processes agree.

Run by hand: ``python benchmarks/precision.py [--config-name demo] [--processes 7]``.

Builds the recipe's reward trainer from a config (``recipes/config/<name>.yaml``: the
ensemble, ``PreferenceLoss`` with its augmentation, ``reward.batch_pairs``, the
segment length), gives it pairs of that shape (distinct random frames over a static
half, as the scenery is static), and times :meth:`RewardTrainer.resolve_precision`'s
measurement: the trainer's own step, forward and backward, float32 and bfloat16
interleaved, under ``reward.threads``. With ``--processes N`` it runs N fresh
processes one after another, each with an empty cache (so each measures; none reads
another's choice), and prints their choices and ratios: they must agree.

The figures hold for the CPU kind printed first.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import torch
from hydra import compose, initialize_config_dir
from tensordict import TensorDict

from torchrl_pref.modules import precision as precision_module
from torchrl_pref.modules.precision import (
    BF16_MARGIN,
    cpu_kind,
    native_bf16,
    num_threads,
    resolve_precision,
)

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "recipes"))
import schema  # noqa: E402, F401  (registers the recipe's typed config)
from utils import make_reward_trainer  # noqa: E402  (the recipes' wiring)

from torchrl_pref import RewardEnsemble  # noqa: E402


def demo_pairs(cfg, frame_shape: tuple[int, ...], action_dim: int, n: int) -> TensorDict:
    """``n`` labelled pairs of the config's segment length and frame shape."""
    gen = torch.Generator().manual_seed(0)
    steps = cfg.pebble.segment
    frames = torch.randint(0, 256, (n, 2, steps, *frame_shape), generator=gen, dtype=torch.uint8)
    half = frame_shape[-2] // 2
    frames[..., :half, :] = frames[:, :, :1, :, :half, :]
    segments = {"pixels": frames}
    if action_dim:
        segments["action"] = torch.rand(n, 2, steps, action_dim, generator=gen)
    return TensorDict(
        segments=TensorDict(segments, batch_size=[n, 2, steps]),
        label=torch.randint(0, 2, (n,), generator=gen).float(),
        batch_size=[n],
    )


def measure_once(config_name: str) -> dict:
    with initialize_config_dir(str(ROOT / "recipes" / "config"), version_base="1.3"):
        cfg = compose(config_name)
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    channels = 1 if cfg.env.grayscale else 3
    frame_shape = (channels, cfg.env.size, cfg.env.size)
    action_dim = 1 if cfg.reward.use_action else 0
    ensemble = RewardEnsemble(
        frame_shape, action_dim=action_dim, num_members=cfg.reward.members, precision="auto"
    )
    trainer = make_reward_trainer(cfg, ensemble)
    pairs = demo_pairs(cfg, frame_shape, action_dim, cfg.reward.batch_pairs)
    with num_threads(cfg.reward.threads):
        seconds = trainer.measure_precisions(pairs)
    choice = resolve_precision("auto", "cpu", measure=lambda: seconds)
    return {"choice": choice, "seconds": seconds, "ratio": seconds["bfloat16"] / seconds["float32"]}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--config-name", default="demo")
    parser.add_argument("--processes", type=int, default=1)
    parser.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        print(json.dumps(measure_once(args.config_name)))
        return 0
    print(f"{cpu_kind()}, native bf16 {native_bf16('cpu')}; torch {torch.__version__}")
    print(f"config {args.config_name}: bf16 chosen where bf16/fp32 < {BF16_MARGIN}")
    choices = []
    for i in range(args.processes):
        with tempfile.TemporaryDirectory() as cache:
            env = {**os.environ, precision_module.CACHE_ENV: cache}
            out = subprocess.run(
                [sys.executable, __file__, "--config-name", args.config_name, "--child"],
                env=env,
                capture_output=True,
                text=True,
                check=True,
            )
        result = json.loads(out.stdout.strip().splitlines()[-1])
        choices.append(result["choice"])
        times = ", ".join(f"{p} {s:.3f} s" for p, s in result["seconds"].items())
        print(f"process {i}: {result['choice']} (step: {times}; bf16/fp32 {result['ratio']:.2f})")
    agree = max(choices.count(c) for c in set(choices))
    print(f"{agree} of {len(choices)} processes agree")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
