"""The return of the uniform random policy on a domain: the floor a learning curve must rise from.

Run: ``python scripts/random_policy_returns.py quadruped_walk sweep_into --episodes 50
--csv docs/data/random_policy_returns.csv``; ``recipes/learning_curves.py --floor`` reads
the CSV as runs of 10-episode means (a run's final eval is the mean of 10 episodes).
Each episode ``i`` runs on ``make_env(domain, seed=1000 + i, pixels=False)`` (the
recipe's evaluation seeds) with actions drawn
uniformly from the action spec; the rliable IQM of the episodes' returns with its 95%
stratified-bootstrap interval is printed beside the CPU kind.
"""

from __future__ import annotations

import argparse
import csv
from pathlib import Path

import numpy as np
import torch

from torchrl_pref.envs import make_env
from torchrl_pref.modules.precision import cpu_kind
from torchrl_pref.studies.aggregate import iqm_interval


def random_returns(domain: str, episodes: int) -> list[float]:
    returns = []
    for i in range(episodes):
        env = make_env(domain, seed=1000 + i, pixels=False, episode_reward=True)
        torch.manual_seed(1000 + i)
        td = env.rollout(100_000, break_when_any_done=True)  # the episode's own time limit
        returns.append(float(td["next", "episode_reward"][-1]))
        env.close()
    return returns


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("domains", nargs="+")
    parser.add_argument("--episodes", type=int, default=50)
    parser.add_argument("--csv", type=Path, default=None)
    args = parser.parse_args()
    rows = []
    print(cpu_kind())
    for domain in args.domains:
        returns = random_returns(domain, args.episodes)
        iqm, low, high = iqm_interval(np.array(returns), 2000)
        interval = f"IQM {iqm:.1f} [{low:.1f}, {high:.1f}]"
        print(f"{domain}: random policy, {args.episodes} episodes, {interval}")
        rows += [{"domain": domain, "episode": i, "return": r} for i, r in enumerate(returns)]
    if args.csv:
        with open(args.csv, "w", newline="") as f:
            writer = csv.DictWriter(f, ["domain", "episode", "return"])
            writer.writeheader()
            writer.writerows(rows)


if __name__ == "__main__":
    main()
