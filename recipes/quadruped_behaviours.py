"""quadruped-walk behaviours: a linear policy improved by augmented random search, with snapshots.

The reward-recovery study (``recipes/reward_recovery.py domain=quadruped_walk``) renders
episodes of every snapshot, from the zero policy (which stands or tips over) to the
best walker, plus random actions, so that its data span the task's returns. Run::

    python recipes/quadruped_behaviours.py            # 30 minutes, runs/quadruped_ars

A finished search (``done.json`` in ``out_dir``) is not redone.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import hydra
import torch
from omegaconf import DictConfig

from torchrl_pref.modules.precision import cpu_model
from torchrl_pref.studies.random_search import augmented_random_search


@hydra.main(config_path="config", config_name="quadruped_behaviours", version_base="1.3")
def main(cfg: DictConfig) -> None:
    out_dir = Path(hydra.utils.to_absolute_path(cfg.out_dir))
    if (out_dir / "done.json").exists():
        print(f"{out_dir} holds a finished search: {(out_dir / 'done.json').read_text()}")
        return
    torch.set_num_threads(cfg.threads)
    snapshots = augmented_random_search(
        "quadruped",
        "walk",
        seconds=cfg.seconds,
        directions=cfg.directions,
        top=cfg.top,
        step_size=cfg.step_size,
        noise=cfg.noise,
        snapshot_every=cfg.snapshot_every,
        eval_episodes=cfg.eval_episodes,
        seed=cfg.seed,
        out_dir=out_dir,
    )
    best = max(snapshots, key=lambda s: s.mean_return)
    done = {
        "best_return": best.mean_return,
        "best_snapshot": snapshots.index(best),
        "episodes": snapshots[-1].episodes,
        "seconds": round(snapshots[-1].seconds, 1),
        "cpu": cpu_model(),
    }
    (out_dir / "done.json").write_text(json.dumps(done, indent=1))
    print(f"best return {best.mean_return:.1f} (snapshot {done['best_snapshot']}) -> {out_dir}")


if __name__ == "__main__":
    main()
