"""PEBBLE recipe overhead against plain TorchRL SAC, side by side in one process.

Run by hand: ``python benchmarks/loop.py [--frames 3000 --domain mountaincar]``.

Rows, on the same env and settings (state policy, utd 1, batch 256):

* ``bare env``: ``env.rollout`` with random actions;
* ``collector``: TorchRL ``Collector`` with the (untrained) actor, no learning;
* ``plain SAC``: collector + state-only replay buffer + one SAC update per frame;
* ``PEBBLE step``: what the recipe does outside reward rounds: also the trajectory
  store (which holds the frames; the SAC buffer keeps none) and the learned reward of
  every new transition.

Also: bytes per stored transition of the recipe's SAC buffer and trajectory store,
against one uint8 frame.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import torch
from omegaconf import OmegaConf
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer

from torchrl_pref import ensemble_rewards
from torchrl_pref.data.steps import segment_steps, transitions
from torchrl_pref.objectives.sac import sac_update

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "recipes"))

from utils import (  # noqa: E402
    make_collector,
    make_environment,
    make_loss_module,
    make_replay_buffer,
    make_reward_model,
    make_sac_agent,
    make_sac_optimizer,
    make_trajectory_store,
)


def rate(fn, frames: int) -> float:
    start = time.perf_counter()
    fn()
    return frames / (time.perf_counter() - start)


def bytes_per_step(rb) -> int:
    """Bytes one stored step takes in a storage (every entry of one slot)."""
    row = rb.storage.get(slice(0, 1))
    return sum(v.numel() * v.element_size() for v in row.values(True, True))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=3000)
    parser.add_argument("--domain", default="mountaincar")
    args = parser.parse_args()
    cfg = OmegaConf.load(REPO / "recipes" / "config" / "pebble_aug.yaml")
    cfg.env.domain = args.domain
    cfg.run_dir = "/tmp/torchrl_pref_loop_bench"
    cfg.collector.total_frames = args.frames
    cfg.collector.init_random_frames = 0
    cfg.replay_buffer.size = args.frames
    env = make_environment(cfg)
    actor, _, qvalue, _ = make_sac_agent(cfg, env)
    ensemble = make_reward_model(cfg, env)

    def bare():
        env.rollout(args.frames, break_when_any_done=False)

    def collect_only():
        for _ in make_collector(cfg, env, actor):
            pass

    def sac_loop(pebble: bool):
        loss, updater = make_loss_module(cfg, actor, qvalue)
        optimizer = make_sac_optimizer(cfg, loss)
        rb = (
            make_replay_buffer(cfg)
            if pebble
            else TensorDictReplayBuffer(
                storage=LazyTensorStorage(cfg.replay_buffer.size),
                batch_size=cfg.replay_buffer.batch_size,
            )
        )
        store = make_trajectory_store(cfg)
        written = 0
        for data in make_collector(cfg, env, actor):
            data = data.reshape(-1)
            steps = transitions(data)
            if pebble:
                store.extend(segment_steps(data, first_step=written))
                steps["next", "reward"] = ensemble_rewards(ensemble, data).unsqueeze(-1)
            else:
                steps["next", "reward"] = steps["true_reward"]
            rb.extend(steps)
            written += data.numel()
            for _ in range(data.numel()):
                sac_update(loss, optimizer, updater, rb.sample())
        return rb, store

    results = {
        "bare env": rate(bare, args.frames),
        "collector": rate(collect_only, args.frames),
        "plain SAC": rate(lambda: sac_loop(False), args.frames),
    }
    holder = {}
    results["PEBBLE step"] = rate(
        lambda: holder.update(zip(("rb", "store"), sac_loop(True), strict=True)), args.frames
    )
    print(f"{args.domain}, {args.frames} frames, torch threads {torch.get_num_threads()}")
    for name, value in results.items():
        print(f"{name:12s} {value:8.1f} frames/s")
    print(f"collection / bare env:      {results['bare env'] / results['collector']:.2f}x slower")
    print(
        f"PEBBLE step / plain SAC:    {results['plain SAC'] / results['PEBBLE step']:.2f}x slower"
    )
    frame = env.observation_spec["pixels"].shape.numel()
    rb, store = holder["rb"], holder["store"]
    sac_bytes, store_bytes = bytes_per_step(rb), bytes_per_step(store)
    print(
        f"bytes per transition: SAC buffer {sac_bytes:.0f} ({sac_bytes / frame:.2f} frames), "
        f"trajectory store {store_bytes:.0f} ({store_bytes / frame:.2f} frames); "
        f"one uint8 frame = {frame} bytes"
    )


if __name__ == "__main__":
    main()
