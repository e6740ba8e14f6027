"""Synthetic preference data: a square moving over a static texture, rewarded for its column."""

from __future__ import annotations

import os
from pathlib import Path

import torch
from tensordict import TensorDict

from tests._envs import textured_background
from torchrl_pref import SimulatedTeacher


def square_trajectories(
    n: int, steps: int, size: int, square: int, generator: torch.Generator
) -> tuple[torch.Tensor, torch.Tensor]:
    """Random walks of a bright square: frames ``[n, T, 3, S, S]`` uint8 and rewards ``[n, T]``.

    The true reward of a step is the square's column over the largest column, so it
    depends on the object's position only, never on the (static) background.
    """
    background = textured_background(size, size, 3, seed=0)
    start = torch.randint(0, size - square + 1, (n, 2), generator=generator)
    moves = torch.randint(-3, 4, (n, steps, 2), generator=generator)
    position = (start[:, None] + moves.cumsum(1)).clamp(0, size - square)
    pixels = torch.arange(size)
    in_rows = (pixels >= position[..., :1]) & (pixels < position[..., :1] + square)
    in_cols = (pixels >= position[..., 1:]) & (pixels < position[..., 1:] + square)
    inside = in_rows[..., :, None] & in_cols[..., None, :]  # [n, T, S, S]
    frames = background.expand(n, steps, 3, size, size)
    frames = torch.where(inside[:, :, None], torch.tensor(230, dtype=torch.uint8), frames)
    return frames.contiguous(), position[..., 1].float() / (size - square)


def labelled_square_pairs(
    n: int, steps: int = 10, size: int = 64, square: int = 8, seed: int = 0
) -> TensorDict:
    """``n`` pairs of square trajectories labelled by the oracle teacher."""
    generator = torch.Generator().manual_seed(seed)
    frames, reward = square_trajectories(2 * n, steps, size, square, generator)
    pairs = TensorDict(
        segments=TensorDict(
            pixels=frames.view(n, 2, steps, 3, size, size),
            true_reward=reward.view(n, 2, steps),
            batch_size=[n, 2, steps],
        ),
        batch_size=[n],
    )
    labels, _ = SimulatedTeacher().label(pairs)
    pairs["label"] = labels
    return pairs


def numbered_steps(
    first: int, n: int, frame=(3, 16, 16), episode: int = 7, reward_scale: float = 0.0
) -> TensorDict:
    """Steps ``first ..`` whose entries say which step they are: episodes of ``episode``
    steps, pixels ``step % 251``, observation ``step``, reward ``step * reward_scale``."""
    ids = torch.arange(first, first + n)
    return TensorDict(
        {
            "pixels": (ids % 251).to(torch.uint8).view(-1, 1, 1, 1).expand(-1, *frame).clone(),
            "observation": ids.float().unsqueeze(-1),
            "is_init": (ids % episode == 0).unsqueeze(-1),
            ("next", "reward"): ids.float().unsqueeze(-1) * reward_scale,
        },
        batch_size=[n],
    )


def sac_and_trajectory_stores(capacity: int, **store_kwargs):
    """The recipe's pair: a SAC replay buffer and the trajectory store, slot for slot."""
    from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer

    from torchrl_pref import TrajectoryStore

    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(capacity), batch_size=8)
    return rb, TrajectoryStore(capacity, **store_kwargs)


def extend_both(rb, store, data: TensorDict) -> None:
    """The recipe's split: frames to the store, the rest to the SAC buffer."""
    store.extend(data.select("pixels", "is_init"))
    rb.extend(data.select("observation", ("next", "reward")))


def make_pairs(first_seq: int, n: int, steps: int = 3, size: int = 8) -> TensorDict:
    """Pairs whose every entry is a function of their sequence number (checkable after reload)."""
    seq = torch.arange(first_seq, first_seq + n)
    pixels = (seq.view(n, 1, 1, 1, 1, 1) % 251).expand(n, 2, steps, 3, size, size).to(torch.uint8)
    return TensorDict(
        segments=TensorDict(pixels=pixels.clone(), batch_size=[n, 2, steps]),
        label=(seq % 3).float() / 2,  # 0, 0.5, 1
        seq=seq,
        batch_size=[n],
    )


def numbered_episode(index: int) -> TensorDict:
    """Episode ``index``: its length and contents follow from the index alone."""
    steps = 5 + index % 4
    generator = torch.Generator().manual_seed(index)
    return TensorDict(
        pixels=torch.randint(0, 256, (steps, 1, 8, 8), dtype=torch.uint8, generator=generator),
        true_reward=torch.rand(steps, generator=generator),
        goal=torch.arange(steps) == steps - 1
        if index % 2
        else torch.zeros(steps, dtype=torch.bool),
        batch_size=[steps],
    )


def collected_steps(n: int, start: int = 0) -> TensorDict:
    """Collected steps as a collector gives them; the observation numbers them."""
    gen = torch.Generator().manual_seed(start)
    observation = torch.arange(start, start + n).float().unsqueeze(-1)
    flag = torch.zeros(n, 1, dtype=torch.bool)
    data = TensorDict(
        pixels=torch.randint(0, 255, (n, 1, 16, 16), generator=gen, dtype=torch.uint8),
        action=torch.rand(n, 1, generator=gen),
        observation=observation,
        is_init=flag.clone(),
        batch_size=[n],
    )
    data["next"] = TensorDict(
        observation=observation + 1, reward=torch.zeros(n, 1), done=flag, terminated=flag,
        truncated=flag, batch_size=[n],
    )  # fmt: skip
    return data


def plant_link(path: Path, how: str, outside: Path) -> None:
    """A link at ``path``: its bytes moved outside and linked back, or a dangling one."""
    if how == "relinked":
        moved = outside / path.name
        os.replace(path, moved)
        path.symlink_to(moved, target_is_directory=moved.is_dir())
    else:
        if path.exists():
            path.unlink()
        path.symlink_to(outside / "dangling")
