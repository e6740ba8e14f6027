"""What a recipe's configuration may hold: types at compose time, every rule before work.

Two layers, both naming the key at fault:

* **Types, at compose time.** :class:`PebbleAugConfig` (dataclasses registered in Hydra's
  ``ConfigStore`` as ``pebble_aug_schema``, the first default of ``pebble_aug.yaml``, the
  pattern of TorchRL's ``torchrl/trainers/algorithms/configs/``): an override of the wrong
  type (``reward.lambda_inv=abc``, ``pebble.segment=1.5``) or a key that does not exist
  fails while Hydra composes, before the recipe runs. The values and their documentation
  live once, in ``pebble_aug.yaml`` (the schema's fields are ``???``: types only).
* **Choices, bounds and cross-key rules**, in :func:`validate_config`, the recipe's first
  call: before a run directory, an env or a net exists, so a bad override costs nothing
  and leaves nothing on disk.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

from hydra.core.config_store import ConfigStore
from omegaconf import MISSING, DictConfig, OmegaConf

from torchrl_pref._extras import require
from torchrl_pref.envs import EPISODE_LENGTHS, episode_length
from torchrl_pref.feedback.queries import SELECTORS
from torchrl_pref.feedback.reward_trainer import SAMPLINGS
from torchrl_pref.modules.precision import PRECISIONS
from torchrl_pref.teachers.simulated import PRESETS
from torchrl_pref.transforms.motion_mask import REGIONS


@dataclass
class CheckpointConfig:
    interval: int = MISSING
    trust_legacy: bool = MISSING


@dataclass
class EnvConfig:
    domain: str = MISSING
    size: int = MISSING
    grayscale: bool = MISSING
    frame_stack: int = MISSING
    fast_render: bool = MISSING
    max_steps: int | None = None


@dataclass
class RayConfig:
    address: str | None = MISSING
    init: dict[str, Any] = field(default_factory=dict)  # ray.init's own arguments
    remote: dict[str, Any] = field(default_factory=dict)  # Ray actor options


@dataclass
class CollectorConfig:
    total_frames: int = MISSING
    frames_per_batch: int = MISSING
    init_random_frames: int = MISSING
    random_action_repeat: int = MISSING
    num_workers: int = MISSING
    backend: str = MISSING
    ray: RayConfig = field(default_factory=RayConfig)


@dataclass
class ReplayBufferConfig:
    size: int = MISSING
    batch_size: int = MISSING


@dataclass
class PolicyConfig:
    obs: str = MISSING
    hidden: list[int] = MISSING
    activation: str = MISSING
    feature_dim: int = MISSING


@dataclass
class OptimConfig:
    lr: float = MISSING
    utd_ratio: float = MISSING
    gamma: float = MISSING
    tau: float = MISSING
    alpha_init: float = MISSING
    min_alpha: float = MISSING
    critic_reset: bool = MISSING
    reset_updates: int = MISSING


@dataclass
class PebbleConfig:
    unsupervised_frames: int = MISSING
    knn_k: int = MISSING
    entropy_standardise: bool = MISSING
    num_interact: int = MISSING
    max_feedback: int = MISSING
    feedback_per_round: int = MISSING
    segment: int = MISSING
    selector: str = MISSING
    large_batch: int = MISSING


@dataclass
class RewardConfig:
    learned: bool = MISSING
    input: str = MISSING
    augment: bool = MISSING
    normalise: bool = MISSING
    nonpositive: bool = MISSING
    sigmas: list[float] = MISSING
    region: str = MISSING
    lambda_inv: float = MISSING
    members: int = MISSING
    threads: int | None = MISSING
    precision: str = MISSING
    use_action: bool = MISSING
    frame: str = MISSING
    lr: float = MISSING
    epochs: int = MISSING
    stop_accuracy: float | None = MISSING
    sampling: str = MISSING
    batch_pairs: int = MISSING
    heldout_pairs: int = MISSING
    heldout_every: int = MISSING


@dataclass
class EvalConfig:
    interval: int = MISSING
    episodes: int = MISSING
    final_episodes: int = MISSING
    video: bool = MISSING


@dataclass
class LoggerConfig:
    backend: str = MISSING
    project: str = MISSING
    exp_name: str = MISSING
    query_videos: int = MISSING


@dataclass
class PebbleAugConfig:
    """``recipes/pebble_aug.py``'s configuration: each key's type (values: pebble_aug.yaml)."""

    seed: int = MISSING
    arm_name: str = MISSING
    device: str = MISSING
    run_dir: str = MISSING
    resume: str | None = MISSING
    skip_finished: bool = MISSING
    threads: int | None = MISSING
    teacher: Any = MISSING  # the teacher group (simulated | human): keys differ per kind
    checkpoint: CheckpointConfig = field(default_factory=CheckpointConfig)
    env: EnvConfig = field(default_factory=EnvConfig)
    collector: CollectorConfig = field(default_factory=CollectorConfig)
    replay_buffer: ReplayBufferConfig = field(default_factory=ReplayBufferConfig)
    policy: PolicyConfig = field(default_factory=PolicyConfig)
    optim: OptimConfig = field(default_factory=OptimConfig)
    pebble: PebbleConfig = field(default_factory=PebbleConfig)
    reward: RewardConfig = field(default_factory=RewardConfig)
    eval: EvalConfig = field(default_factory=EvalConfig)
    logger: LoggerConfig = field(default_factory=LoggerConfig)


ConfigStore.instance().store(name="pebble_aug_schema", node=PebbleAugConfig)


#: Every key that takes one of a few values, and those values.
CHOICES = {
    "pebble.selector": tuple(SELECTORS),
    "reward.region": tuple(REGIONS),
    "reward.sampling": tuple(SAMPLINGS),
    "reward.precision": tuple(PRECISIONS),
    "reward.frame": ("before", "after"),
    "reward.input": ("pixels", "state"),  # the frame r(s_t, a_t) reads: PEBBLE's, or the next
    "policy.obs": ("state", "pixels"),
    "policy.activation": ("relu", "tanh"),  # utils.ACTIVATIONS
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
    for key, null in (
        ("threads", "torch's default"),
        ("reward.threads", "torch's default"),
        ("env.max_steps", "the domain's limit"),
    ):
        value = OmegaConf.select(cfg, key)
        if value is not None and (
            not isinstance(value, int) or isinstance(value, bool) or value < 1
        ):
            raise ValueError(f"{key} must be null ({null}) or an integer >= 1, got {value!r}.")
    length = episode_length(cfg.env.domain, cfg.env.max_steps)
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
    every = cfg.reward.heldout_every
    if not isinstance(every, int) or isinstance(every, bool) or every < 0 or every == 1:
        raise ValueError(
            f"reward.heldout_every must be 0 (no held-out episodes) or an integer >= 2, "
            f"got {every!r}."
        )
