"""The return of the uniform random policy on a domain: the floor a learning curve must rise from.

Run: ``python scripts/random_policy_returns.py quadruped_walk sweep_into --episodes 50
--csv docs/data/random_policy_returns.csv``; ``recipes/learning_curves.py --floor`` reads
the CSV as runs of 10-episode means (a run's final eval is the mean of 10 episodes).
Each episode ``i`` runs on ``make_env(domain, seed=1000 + i, pixels=False)`` (the
recipe's evaluation seeds) with actions drawn
uniformly from the action spec; the rliable IQM of the episodes' returns with its 95%
stratified-bootstrap interval is printed beside the CPU kind.

``--eval-seed S --repeats R``: the starts a run's seeded evaluation sees (``eval.seed=S``:
one env, ``set_seed(S)``, then ``--episodes`` consecutive episodes), played ``R`` times
with other random actions (torch seeds 1000 + r); ``learning_curves.py --floor
--floor-episodes <episodes>`` then reads each repeat as a run on the runs' own starts.

On quadruped-walk the CSV also holds each episode's ``start_upright`` (the torso's z-axis
projected on the world's at the reset, dm_control's ``torso_upright``: 1 upright, -1
upturned), since the start decides much of a random episode's return there.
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


def start_upright(env) -> float | None:
    """The torso's uprightness in the env's current state (dm_control's quadruped); None
    for a domain without one."""
    physics = getattr(getattr(env.base_env, "_env", None), "physics", None)
    if physics is None or not hasattr(physics, "torso_upright"):
        return None
    return float(physics.torso_upright())


def episode(env) -> tuple[float, float | None]:
    """``(return, start_upright)`` of one random episode from a reset."""
    start = env.reset()
    upright = start_upright(env)
    td = env.rollout(100_000, break_when_any_done=True, auto_reset=False, tensordict=start)
    return float(td["next", "episode_reward"][-1]), upright


def random_returns(domain: str, episodes: int) -> list[tuple[float, float | None]]:
    """``(return, start_upright)`` of each episode, episode ``i`` on seed ``1000 + i``."""
    out = []
    for i in range(episodes):
        env = make_env(domain, seed=1000 + i, pixels=False, episode_reward=True)
        torch.manual_seed(1000 + i)
        out.append(episode(env))
        env.close()
    return out


def seeded_returns(
    domain: str, episodes: int, eval_seed: int, repeats: int
) -> list[tuple[float, float | None]]:
    """The ``episodes`` starts of an evaluation seeded with ``eval_seed``, ``repeats`` times."""
    env = make_env(domain, seed=1000, pixels=False, episode_reward=True)
    out = []
    for r in range(repeats):
        torch.manual_seed(1000 + r)
        env.set_seed(eval_seed)
        out += [episode(env) for _ in range(episodes)]
    env.close()
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("domains", nargs="+")
    parser.add_argument("--episodes", type=int, default=50)
    parser.add_argument("--csv", type=Path, default=None)
    parser.add_argument("--eval-seed", type=int, default=None, help="a run's eval.seed")
    parser.add_argument("--repeats", type=int, default=1, help="with --eval-seed")
    args = parser.parse_args()
    rows = []
    print(cpu_kind())
    for domain in args.domains:
        if args.eval_seed is None:
            episodes = random_returns(domain, args.episodes)
        else:
            episodes = seeded_returns(domain, args.episodes, args.eval_seed, args.repeats)
        returns = [r for r, _ in episodes]
        iqm, low, high = iqm_interval(np.array(returns), 2000)
        interval = f"IQM {iqm:.1f} [{low:.1f}, {high:.1f}]"
        print(f"{domain}: random policy, {len(episodes)} episodes, {interval}")
        rows += [
            {"domain": domain, "episode": i, "return": r, "start_upright": up}
            for i, (r, up) in enumerate(episodes)
        ]
    if args.csv:
        with open(args.csv, "w", newline="") as f:
            writer = csv.DictWriter(f, ["domain", "episode", "return", "start_upright"])
            writer.writeheader()
            writer.writerows(rows)


if __name__ == "__main__":
    main()
