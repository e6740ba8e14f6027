"""The paper's domains on rendered pixels (``make_env``), MountainCar's fast drawing, and
which pixels of a frame are scenery. Needs the ``envs`` extra when an env is made."""

from torchrl_pref.envs.domains import (
    DOMAINS,
    EPISODE_LENGTHS,
    TERMINATES_AT_GOAL,
    episode_length,
    make_env,
    seed_everything,
)

__all__ = [
    "DOMAINS",
    "EPISODE_LENGTHS",
    "TERMINATES_AT_GOAL",
    "episode_length",
    "make_env",
    "seed_everything",
]
