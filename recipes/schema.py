"""What a recipe's configuration may hold: every rule checked before any work, naming the key.

:func:`validate_config` runs first in ``pebble_aug.main``, before a run directory, an
env or a net exists, so a bad override (``reward.lambda_inv=nan``,
``pebble.selector=bogus``) costs nothing and leaves nothing on disk.
"""

from __future__ import annotations

import math

from omegaconf import DictConfig, OmegaConf

from torchrl_pref._extras import require
from torchrl_pref.envs import EPISODE_LENGTHS
from torchrl_pref.feedback.queries import SELECTORS
from torchrl_pref.feedback.reward_trainer import SAMPLINGS
from torchrl_pref.modules.precision import PRECISIONS
from torchrl_pref.teachers.simulated import PRESETS
from torchrl_pref.transforms.motion_mask import REGIONS

#: Every key that takes one of a few values, and those values.
CHOICES = {
    "pebble.selector": tuple(SELECTORS),
    "reward.region": tuple(REGIONS),
    "reward.sampling": tuple(SAMPLINGS),
    "reward.precision": tuple(PRECISIONS),
    "reward.frame": ("before", "after"),
    "reward.input": ("pixels", "state"),  # the frame r(s_t, a_t) reads: PEBBLE's, or the next
    "policy.obs": ("state", "pixels"),
    "logger.backend": ("csv", "wandb", "none"),
    "teacher.kind": ("simulated", "human"),
    "teacher.preset": tuple(PRESETS),  # simulated teachers only
    "env.domain": tuple(EPISODE_LENGTHS),
    "collector.backend": ("local", "ray"),
}


def _is_number(value) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def validate_config(cfg: DictConfig) -> None:
    """Refuse a bad configuration before any work, naming the key (and the rule it breaks)."""
    at_least = {
        "collector.total_frames": 1,
        "collector.frames_per_batch": 1,
        "collector.num_workers": 1,
        "collector.init_random_frames": 0,
        "collector.random_action_repeat": 1,
        "replay_buffer.size": 1,
        "replay_buffer.batch_size": 1,
        "pebble.unsupervised_frames": 0,
        "pebble.num_interact": 1,
        "pebble.max_feedback": 0,
        "pebble.feedback_per_round": 1,
        "pebble.segment": 1,
        "pebble.large_batch": 1,
        "pebble.knn_k": 1,
        "reward.members": 1,
        "reward.epochs": 1,
        "reward.batch_pairs": 1,
        "reward.heldout_pairs": 1,
        "eval.interval": 1,
        "eval.episodes": 1,
        "eval.final_episodes": 1,
        "checkpoint.interval": 1,
        "optim.reset_updates": 0,
    }
    for key, low in at_least.items():
        value = OmegaConf.select(cfg, key)
        if not isinstance(value, int) or isinstance(value, bool) or value < low:
            raise ValueError(f"{key} must be an integer >= {low}, got {value!r}.")
    for key in ("optim.lr", "reward.lr", "optim.tau", "optim.gamma"):
        value = OmegaConf.select(cfg, key)
        if not _is_number(value) or not 0 < value <= 1:
            raise ValueError(f"{key} must be a number in (0, 1], got {value!r}.")
    # finite numbers (NaN fails every comparison, so each rule asks for what it accepts)
    for key, low, nullable in (
        ("reward.lambda_inv", 0.0, False),
        ("optim.alpha_init", None, False),
        ("optim.min_alpha", 0.0, False),
        ("reward.stop_accuracy", None, True),
        ("teacher.equal_threshold", 0.0, True),
    ):
        value = OmegaConf.select(cfg, key, default=None)
        if value is None and nullable:
            continue
        rule = "> 0" if low is None else f">= {low:g}"
        if (
            not _is_number(value)
            or not math.isfinite(value)
            or not (value > 0 if low is None else value >= low)
        ):
            null = " or null" if nullable else ""
            raise ValueError(f"{key} must be a finite number {rule}{null}, got {value!r}.")
    sigmas = cfg.reward.sigmas
    if (
        not OmegaConf.is_list(sigmas)
        or not sigmas
        or not all(_is_number(s) and math.isfinite(s) and s > 0 for s in sigmas)
    ):
        raise ValueError(
            f"reward.sigmas must be a non-empty list of finite numbers > 0, got {sigmas!r}."
        )
    for key, choices in CHOICES.items():
        if key == "teacher.preset" and cfg.teacher.kind != "simulated":
            continue
        if OmegaConf.select(cfg, key) not in choices:
            raise ValueError(
                f"{key} must be one of {list(choices)}, got {OmegaConf.select(cfg, key)!r}."
            )
    if cfg.reward.input == "state" and cfg.reward.augment:
        raise ValueError(
            "reward.augment=true augments frames, but reward.input=state reads state vectors: "
            "set reward.augment=false (PEBBLE from states)."
        )
    length = EPISODE_LENGTHS[cfg.env.domain]
    if cfg.pebble.segment > length:
        raise ValueError(
            f"pebble.segment={cfg.pebble.segment} is longer than an episode of {cfg.env.domain} "
            f"({length} steps)."
        )
    if cfg.replay_buffer.size < cfg.pebble.segment:
        raise ValueError(
            f"replay_buffer.size={cfg.replay_buffer.size} must hold at least one segment "
            f"(pebble.segment={cfg.pebble.segment})."
        )
    if cfg.collector.total_frames < cfg.collector.frames_per_batch:
        raise ValueError(
            f"collector.total_frames={cfg.collector.total_frames} is less than one batch "
            f"(collector.frames_per_batch={cfg.collector.frames_per_batch})."
        )
    if cfg.collector.backend == "ray":
        require("ray", "ray")  # before any env is built
    workers = cfg.collector.num_workers
    if cfg.collector.frames_per_batch % workers:
        raise ValueError(
            f"collector.frames_per_batch={cfg.collector.frames_per_batch} must be a multiple of "
            f"collector.num_workers={workers} (each env steps the same number of times)."
        )
    for key in ("threads", "reward.threads"):
        threads = OmegaConf.select(cfg, key)
        if threads is not None and (
            not isinstance(threads, int) or isinstance(threads, bool) or threads < 1
        ):
            raise ValueError(
                f"{key} must be null (torch's default) or an integer >= 1, got {threads!r}."
            )
    every = cfg.reward.heldout_every
    if not isinstance(every, int) or isinstance(every, bool) or every < 0 or every == 1:
        raise ValueError(
            f"reward.heldout_every must be 0 (no held-out episodes) or an integer >= 2, "
            f"got {every!r}."
        )
