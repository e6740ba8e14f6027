"""What the kill batteries' children run: loops that write until a SIGKILL stops them.

Forked from ``tests._processes``'s server, which imports this module beforehand (a module
imported while a child unpickles its target would make that child a temporary directory
that nobody removes once it is killed).
"""

from __future__ import annotations

import os
import time

from tests._synthetic import (
    extend_both,
    make_pairs,
    numbered_episode,
    numbered_steps,
    sac_and_trajectory_stores,
)
from torchrl_pref import PreferenceBuffer
from torchrl_pref.checkpoints import RunCheckpoints
from torchrl_pref.studies import EpisodeCache

#: The frame of the checkpoint battery's steps.
FRAME = (3, 16, 16)


def use_lock(kind: str) -> None:
    """The preference buffer's lock in this process: ``flock`` or (as where ``fcntl``
    does not exist) ``filelock``."""
    from torchrl_pref.data import preference_buffer

    if kind == "filelock":
        preference_buffer.fcntl = None


def append_pairs_forever(path: str, log: str, ready, lock: str = "flock") -> None:
    """Appends three numbered pairs at a time, logging each committed end."""
    use_lock(lock)
    buffer = PreferenceBuffer(path, capacity=40)
    seq = len(buffer) and int(buffer[-1:]["seq"][0]) + 1
    fd = os.open(log, os.O_WRONLY | os.O_CREAT | os.O_APPEND)
    ready.set()
    while True:
        buffer.extend(make_pairs(seq, 3))
        seq += 3
        os.write(fd, f"{seq}\n".encode())  # committed up to seq


def append_hundred_pairs(path: str, first: int, go, lock: str = "flock") -> None:
    """Waits for ``go``, then appends pairs ``first .. first + 99`` one at a time (both
    writers create the directory if it is not there yet)."""
    use_lock(lock)
    go.wait()
    buffer = PreferenceBuffer(path, capacity=500, sync=True)
    for seq in range(first, first + 100):
        buffer.extend(make_pairs(seq, 1))


def checkpoint_stores(capacity: int):
    """The SAC buffer and trajectory store the checkpoint tests fill and check."""
    return sac_and_trajectory_stores(capacity, holdout_every=3)


def collected(first: int, n: int, episode: int = 7):
    """Steps ``first .. first + n - 1`` of the checkpoint tests, each saying which it is."""
    return numbered_steps(first, n, FRAME, episode)


def extend(rb, store, first: int, n: int) -> None:
    """Those steps into both stores, as the recipe splits them."""
    extend_both(rb, store, collected(first, n))


def checkpoint_forever(run: str, capacity: int, batch: int, log: str) -> None:
    """Resumes ``run``'s checkpoint (if any), then adds ``batch`` steps and saves, logging
    each saved frame count."""
    rb, store = checkpoint_stores(capacity)
    checkpoints = RunCheckpoints(run, capacity=capacity)
    first = checkpoints.load(rb, store)["frames"] if checkpoints.exists() else 0
    while True:
        extend(rb, store, first, batch)
        first += batch
        checkpoints.save({"frames": first}, rb, store)
        with open(log, "a") as f:
            f.write(f"{first}\n")


def _slow_episode(index: int):
    time.sleep(0.02)
    return numbered_episode(index)


def fill_episode_cache(directory: str) -> None:
    """Fills an episode cache with numbered episodes, a little slowly."""
    EpisodeCache(directory).fill(10_000, _slow_episode, lambda i: f"b{i}", log=None)


def small_reward_ensemble():
    """A reward ensemble of a few kB (two DrQ members on 16x16 frames), in float32."""
    from torchrl_pref import RewardEnsemble

    return RewardEnsemble(
        (3, 16, 16), num_members=2, encoder="drq", precision="float32", feature_dim=8, hidden_dim=8
    )


def numbered_reward_model(ensemble, number: int):
    """``ensemble`` marked as save ``number``: its first weight filled with it."""
    import torch

    with torch.no_grad():
        next(ensemble.parameters()).fill_(float(number))
    return ensemble


def save_reward_models_forever(directory: str, first: int, log: str, ready) -> None:
    """Saves the ensemble as model ``first``, ``first + 1``, ... (stats ``(number, 1)`` and
    its first weight say which), logging each number once its save returned."""
    ensemble = small_reward_ensemble()
    fd = os.open(log, os.O_WRONLY | os.O_CREAT | os.O_APPEND)
    ready.set()
    number = first
    while True:
        numbered_reward_model(ensemble, number).save(directory, stats=(float(number), 1.0))
        os.write(fd, f"{number}\n".encode())
        number += 1
