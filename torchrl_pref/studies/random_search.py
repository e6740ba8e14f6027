"""Augmented random search (Mania et al., 2018, ARS V2-t) of a linear policy on a dm_control task.

The offline reward-recovery study needs quadruped-walk episodes whose returns span
the task: random actions stand the robot up or tip it over (returns ~100-500: the
walk reward pays 0.5 a step for standing upright), a good walker earns ~1000. ARS
improves a linear policy on the true reward from the state, without rendering,
within a wall-clock budget, and keeps snapshots along the way (each a
:class:`torchrl_pref.studies.behaviours.LinearPolicy`), so the data hold every level.

It steps dm_control directly with NumPy: measured on a 2-core Xeon, a 1000-step
episode of a linear policy takes 0.25 s there against 1.36 s through TorchRL's
``DMControlEnv`` (per-step TensorDict overhead), and ARS is nothing but episodes.
The policy reads the state as ``make_env(..., pixels=False)`` lays it out
(observation entries concatenated in sorted key order), so a snapshot runs as is
in the package's env to render its episodes.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from torchrl_pref.studies.behaviours import LinearPolicy


def flat_observation(observation: dict) -> np.ndarray:
    """dm_control's observation dict as one vector, keys in sorted order (as ``make_env``)."""
    return np.concatenate(
        [np.asarray(observation[k], np.float64).ravel() for k in sorted(observation)]
    )


class _RunningStats:
    """Welford's running mean and variance of the states seen (ARS's V2 normalisation)."""

    def __init__(self, dim: int) -> None:
        self.count, self.mean, self.m2 = 0, np.zeros(dim), np.zeros(dim)

    def update(self, states: np.ndarray) -> None:
        new = states.shape[0]
        mean = states.mean(0)
        delta = mean - self.mean
        total = self.count + new
        self.m2 += ((states - mean) ** 2).sum(0) + delta**2 * self.count * new / total
        self.mean += delta * new / total
        self.count = total

    @property
    def std(self) -> np.ndarray:
        if self.count < 2:
            return np.ones_like(self.mean)
        return np.sqrt(self.m2 / (self.count - 1)).clip(1e-2)


@dataclass
class Snapshot:
    """The policy at one moment of the search, with its return (mean of ``eval_episodes``)."""

    seconds: float
    episodes: int
    iteration: int
    mean_return: float
    policy: LinearPolicy


def augmented_random_search(
    domain: str = "quadruped",
    task: str = "walk",
    seconds: float = 1800.0,
    directions: int = 16,
    top: int = 8,
    step_size: float = 0.02,
    noise: float = 0.03,
    episode_steps: int = 1000,
    snapshot_every: float = 120.0,
    eval_episodes: int = 2,
    seed: int = 0,
    iterations: int | None = None,
    out_dir: str | Path | None = None,
    log: Callable[[str], None] | None = print,
) -> list[Snapshot]:
    """ARS V2-t on ``domain``/``task`` for ``seconds`` of wall time; snapshots along the way.

    Each iteration perturbs the weights along ``directions`` Gaussian directions
    (both signs), runs one episode per perturbation, both signs of a direction from
    the same initial state (common random numbers: quadruped-walk starts in a random
    orientation, sometimes upside down, which otherwise swamps the difference), and
    steps along the ``top`` directions by return difference, scaled by their returns'
    std; states are normalised by running statistics (V2). A snapshot (the unperturbed
    policy and its return over ``eval_episodes`` fixed initial states) is taken at the
    start, every ``snapshot_every`` seconds and at the end.

    Args:
        domain, task: the dm_control suite task.
        seconds: wall-clock budget of the search.
        directions, top, step_size, noise: ARS's N, b, alpha and nu.
        episode_steps: steps per episode (the task's time limit: 1000).
        snapshot_every: seconds between snapshots.
        eval_episodes: episodes that score a snapshot.
        seed: seeds the directions and the tasks' initial states.
        iterations: stop after this many iterations, if sooner than ``seconds``.
        out_dir: if given, each snapshot is written there as it is taken
            (``snapshot_<i>.pt``, tensors only, and ``snapshots.json``).
        log: called with a line per snapshot (``None``: silent).

    Returns:
        The snapshots, first (zero weights) to last.

    Examples:
        >>> snaps = augmented_random_search(seconds=2, directions=2, top=1, episode_steps=50,
        ...                                 snapshot_every=1, eval_episodes=1, log=None)
        >>> snaps[0].iteration, snaps[-1].iteration > 0, snaps[-1].policy.weight.shape
        (0, True, torch.Size([12, 78]))
    """
    from dm_control import suite  # the `envs` extra

    if not 0 < top <= directions:
        raise ValueError(f"top must be in [1, directions={directions}], got {top}.")
    rng = np.random.default_rng(seed)
    env = suite.load(domain, task, task_kwargs={"random": seed})
    spec = env.action_spec()
    low, high = spec.minimum, spec.maximum
    obs_dim = flat_observation(env.reset().observation).shape[0]
    weights = np.zeros((spec.shape[0], obs_dim))
    stats = _RunningStats(obs_dim)
    episodes = 0

    def episode(
        matrix: np.ndarray, mean: np.ndarray, std: np.ndarray, start: int
    ) -> tuple[float, np.ndarray]:
        env.task.random.seed(start)  # the initial state (quadruped: a random orientation)
        step = env.reset()
        states, total = [], 0.0
        for _ in range(episode_steps):
            state = flat_observation(step.observation)
            states.append(state)
            step = env.step(np.clip(matrix @ ((state - mean) / std), low, high))
            total += step.reward or 0.0
            if step.last():
                break
        return total, np.stack(states)

    snapshots: list[Snapshot] = []
    start = time.perf_counter()

    def snapshot(iteration: int) -> None:
        mean, std = stats.mean.copy(), stats.std
        returns = [episode(weights, mean, std, 10**6 + k)[0] for k in range(eval_episodes)]
        policy = LinearPolicy(weights, mean, std, low=low, high=high)
        snap = Snapshot(
            time.perf_counter() - start, episodes, iteration, float(np.mean(returns)), policy
        )
        snapshots.append(snap)
        if out_dir is not None:
            out = Path(out_dir)
            out.mkdir(parents=True, exist_ok=True)
            torch.save(policy.state_dict(), out / f"snapshot_{len(snapshots) - 1}.pt")
            table = [
                {k: getattr(s, k) for k in ("seconds", "episodes", "iteration", "mean_return")}
                for s in snapshots
            ]
            (out / "snapshots.json").write_text(json.dumps(table, indent=1))
        if log is not None:
            log(
                f"ARS {domain}-{task}: iteration {iteration}, {episodes} episodes, "
                f"{snap.seconds:.0f} s: return {snap.mean_return:.1f}"
            )

    snapshot(0)
    next_snapshot, iteration = snapshot_every, 0
    while time.perf_counter() - start < seconds and iteration != iterations:
        deltas = rng.standard_normal((directions, *weights.shape))
        starts = rng.integers(0, 10**6, directions)
        mean, std = stats.mean.copy(), stats.std
        plus, minus = np.empty(directions), np.empty(directions)
        for i, delta in enumerate(deltas):
            # both signs from one initial state: the difference is the perturbation's
            plus[i], s_plus = episode(weights + noise * delta, mean, std, starts[i])
            minus[i], s_minus = episode(weights - noise * delta, mean, std, starts[i])
            stats.update(np.concatenate([s_plus, s_minus]))
        episodes += 2 * directions
        best = np.argsort(-np.maximum(plus, minus))[:top]
        spread = np.concatenate([plus[best], minus[best]]).std()
        step = np.tensordot(plus[best] - minus[best], deltas[best], axes=1)
        weights = weights + step_size / (top * max(spread, 1e-8)) * step
        iteration += 1
        if time.perf_counter() - start >= next_snapshot:
            snapshot(iteration)
            next_snapshot += snapshot_every
    if snapshots[-1].iteration != iteration:
        snapshot(iteration)
    return snapshots
