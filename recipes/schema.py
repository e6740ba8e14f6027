"""What a recipe's configuration may hold: types at compose time, every rule before work.

Two layers, both naming the key at fault:

* **Types, at compose time.** :class:`PebbleAugConfig` (dataclasses registered in Hydra's
  ``ConfigStore`` as ``pebble_aug_schema``, the first default of ``pebble_aug.yaml``, the
  pattern of TorchRL's ``torchrl/trainers/algorithms/configs/``): an override of the wrong
  type (``reward.lambda_inv=abc``, ``pebble.segment=1.5``) or a key that does not exist
  fails while Hydra composes, before the recipe runs. The values and their documentation
  live once, in ``pebble_aug.yaml`` (the schema's fields are ``???``: types and rules).
* **Every key's rule, on its field**: each field of the dataclasses below carries its
  :class:`Rule` (bounds, choices taken from their owners' constants, lengths, what null
  means); :func:`validate_config`, the recipe's first call, applies them all generically
  (``tests/recipes/test_pebble_aug.py`` checks that every field has one), then the few rules that
  tie keys together (:func:`cross_key_rules`: a segment within an episode, the buffers'
  sizes against this machine's memory and disk, ...). All of it runs before a run
  directory, an env or a net exists, so a bad override costs nothing and leaves nothing
  on disk.

Each key has one home per kind of fact: its value and documentation in ``pebble_aug.yaml``
(the group ``teacher/*.yaml`` for the teacher's), its type and rule here.
"""

from __future__ import annotations

import math
import os
import shutil
from collections.abc import Callable
from dataclasses import dataclass, field, fields, is_dataclass
from pathlib import Path
from typing import Any, Union, get_args, get_origin, get_type_hints

from hydra.core.config_store import ConfigStore
from omegaconf import MISSING, DictConfig, OmegaConf

from torchrl_pref._extras import require
from torchrl_pref.envs import episode_length
from torchrl_pref.envs.domains import DOMAINS, split_name
from torchrl_pref.feedback.queries import SELECTORS
from torchrl_pref.feedback.reward_trainer import SAMPLINGS
from torchrl_pref.modules.precision import PRECISIONS
from torchrl_pref.teachers.simulated import PRESETS
from torchrl_pref.transforms.motion_mask import REGIONS

#: The largest count of frames (or steps) any key may ask for: a bound, not a goal.
MAX_FRAMES = 10**9
#: The largest count of episodes or updates a key may ask for.
MAX_COUNT = 10**6


@dataclass(frozen=True)
class Rule:
    """What a key accepts beyond its type (the field's annotation).

    Attributes:
        low, high: a number's inclusive bounds (``open_low``: ``low`` itself refused).
        choices: the only values a text may take (its owner's constant).
        length: a text's or a list's (shortest, longest) length.
        items: the rule of a list's items (their type: the annotation's).
        null: what null means, for a key whose annotation allows None.
        check: a further test of an accepted value: the words of what it must be when it
            is refused (``reward.heldout_every``: not 1), None when it passes.
        entries: a mapping's rule for the values it passes on (``collector.ray.init``).
    """

    low: float | None = None
    high: float | None = None
    open_low: bool = False
    choices: tuple | None = None
    length: tuple[int, int] | None = None
    items: Rule | None = None
    null: str | None = None
    check: Callable[[Any], str | None] | None = None
    entries: str | None = None


def rule(low=None, high=None, **kwargs) -> Any:
    """A schema field and its :class:`Rule` (its value: the YAML's; ``???`` here)."""
    return field(default=MISSING, metadata={"rule": Rule(low, high, **kwargs)})


def _text(low: int = 1, high: int = 128, **kwargs) -> Any:
    return rule(length=(low, high), **kwargs)


def _no_blank(value: str) -> str | None:
    if not value.strip() or "\0" in value:
        return "a text that is not blank and holds no NUL"
    return None


def _path_part(value: str) -> str | None:
    if value.strip() in ("", ".", "..") or any(c in value for c in "/\\\0"):
        return "a name usable as one directory (not blank, '.', '..', no '/' or NUL)"
    return None


def _not_one(value: int) -> str | None:
    return "0 (no held-out episodes) or an integer >= 2" if value == 1 else None


def _domain(value: str) -> str | None:
    try:
        split_name(value)
    except ValueError:
        return (
            f"one of {', '.join(DOMAINS)}, or gym:<Gymnasium id>, dm_control:<domain>-<task> "
            "or metaworld:<task>"
        )
    return None


def _device(value: str) -> str | None:
    import torch

    try:
        device = torch.device(value)
    except (RuntimeError, ValueError):
        return "a torch device (cpu, cuda, cuda:N)"
    if device.type == "cuda":
        count = torch.cuda.device_count() if torch.cuda.is_available() else 0
        if (device.index or 0) >= count:
            return f"a device of this machine (CUDA devices here: {count})"
    elif device.type != "cpu":
        return "cpu, cuda or cuda:N"
    return None


@dataclass
class CheckpointConfig:
    interval: int = rule(1, MAX_FRAMES)
    trust_legacy: bool = MISSING


@dataclass
class EnvConfig:
    # a preset, or an env by name: gym:<id>, dm_control:<domain>-<task>, metaworld:<task>
    domain: str = _text(1, 256, check=_domain)
    size: int = rule(36, 512)  # 36: the smallest frame the reward's Nature-DQN convolutions read
    grayscale: bool = MISSING
    frame_stack: int = rule(1, 16)
    fast_render: bool = MISSING
    reflections: bool = MISSING
    max_steps: int | None = field(
        default=None, metadata={"rule": Rule(1, MAX_COUNT, null="the domain's limit")}
    )


#: What a mapping passed on to Ray may hold (Ray checks its own arguments' names).
RAY_ENTRIES = "null, true/false, a text, a finite number >= 0 or a list or mapping of them"


@dataclass
class RayConfig:
    address: str | None = _text(1, 1024, null="start a local Ray instance", check=_no_blank)
    init: dict[str, Any] = field(  # ray.init's own arguments
        default_factory=dict, metadata={"rule": Rule(entries=RAY_ENTRIES)}
    )
    remote: dict[str, Any] = field(  # Ray actor options
        default_factory=dict, metadata={"rule": Rule(entries=RAY_ENTRIES)}
    )


@dataclass
class CollectorConfig:
    total_frames: int = rule(1, MAX_FRAMES)
    frames_per_batch: int = rule(1, MAX_COUNT)
    init_random_frames: int = rule(0, MAX_FRAMES)
    random_action_repeat: int = rule(1, MAX_COUNT)
    num_workers: int = rule(1, 256)
    backend: str = rule(choices=("local", "ray"))
    ray: RayConfig = field(default_factory=RayConfig)


@dataclass
class ReplayBufferConfig:
    size: int = rule(1, MAX_FRAMES)  # and this machine's memory (cross_key_rules)
    batch_size: int = rule(1, MAX_COUNT)


@dataclass
class PolicyConfig:
    obs: str = rule(choices=("state", "pixels"))
    hidden: list[int] = field(
        default=MISSING, metadata={"rule": Rule(length=(1, 8), items=Rule(1, 4096))}
    )
    activation: str = rule(choices=("relu", "tanh"))  # utils.ACTIVATIONS
    feature_dim: int = rule(1, 4096)


@dataclass
class OptimConfig:
    lr: float = rule(0, 1, open_low=True)
    utd_ratio: float = rule(0, 1000, open_low=True)
    gamma: float = rule(0, 1, open_low=True)
    tau: float = rule(0, 1, open_low=True)
    alpha_init: float = rule(0, 1e6, open_low=True)
    min_alpha: float = rule(0, 1e6)
    critic_reset: bool = MISSING
    reset_updates: int = rule(0, MAX_COUNT)


@dataclass
class PebbleConfig:
    unsupervised_frames: int = rule(0, MAX_FRAMES)
    knn_k: int = rule(1, 1000)
    entropy_standardise: bool = MISSING
    num_interact: int = rule(1, MAX_FRAMES)
    max_feedback: int = rule(0, MAX_COUNT)  # and this machine's disk (cross_key_rules)
    feedback_per_round: int = rule(1, 100_000)
    segment: int = rule(1, MAX_COUNT)  # within an episode (cross_key_rules)
    selector: str = rule(choices=tuple(SELECTORS))
    large_batch: int = rule(1, 1000)


@dataclass
class RewardConfig:
    learned: bool = MISSING
    constant: float | None = rule(-1e6, 1e6, null="the true reward")
    # the frame r(s_t, a_t) reads: PEBBLE's, or the state beside it
    input: str = rule(choices=("pixels", "state"))
    augment: bool = MISSING
    normalise: bool = MISSING
    nonpositive: bool = MISSING
    sigmas: list[float] = field(
        default=MISSING, metadata={"rule": Rule(length=(1, 8), items=Rule(0, 100, open_low=True))}
    )
    region: str = rule(choices=tuple(REGIONS))
    lambda_inv: float = rule(0, 1e6)
    members: int = rule(1, 64)
    threads: int | None = rule(1, 1024, null="torch's default")
    precision: str = rule(choices=tuple(PRECISIONS))
    use_action: bool = MISSING
    frame: str = rule(choices=("before", "after"))
    lr: float = rule(0, 1, open_low=True)
    epochs: int = rule(1, MAX_COUNT)
    stop_accuracy: float | None = rule(0, 1, open_low=True, null="train every epoch")
    sampling: str = rule(choices=tuple(SAMPLINGS))
    batch_pairs: int = rule(1, MAX_COUNT)
    heldout_pairs: int = rule(1, MAX_COUNT)
    heldout_every: int = rule(0, MAX_COUNT, check=_not_one)
    load: str | None = _text(1, 4096, null="learn one from preferences", check=_no_blank)


@dataclass
class EvalConfig:
    interval: int = rule(1, MAX_FRAMES)
    episodes: int = rule(1, 10_000)
    final_episodes: int = rule(1, 10_000)
    seed: int | None = rule(0, 2**31 - 1, null="new starts at each evaluation")
    video: bool = MISSING


@dataclass
class LoggerConfig:
    backend: str = rule(choices=("csv", "wandb", "none"))
    project: str = _text(check=_no_blank)
    exp_name: str = _text(check=_path_part)  # a directory of the logs (and of run_dir's default)
    query_videos: int = rule(0, 1000)
    # wandb's grouping of a sweep's runs (each null: the default the recipe names)
    group: str | None = _text(1, 128, null="<exp_name>-<arm_name>", check=_no_blank)
    job_type: str | None = _text(1, 64, null="the teacher's kind", check=_no_blank)
    name: str | None = _text(1, 128, null="<exp_name>-<arm_name>-seed<seed>", check=_no_blank)


@dataclass
class SimulatedTeacherConfig:
    """``teacher=simulated`` (``teacher/simulated.yaml``)."""

    kind: str = rule(choices=("simulated",))
    preset: str = rule(choices=tuple(PRESETS))
    equal_threshold: float | None = rule(0, 1e12, null="the preset's")


@dataclass
class HumanTeacherConfig:
    """``teacher=human`` (``teacher/human.yaml``)."""

    kind: str = rule(choices=("human",))
    timeout_s: float = rule(0, 7 * 24 * 3600, open_low=True)  # a week: a bound, not a goal
    answers_per_query: int = rule(1, 100)
    host: str = _text(1, 253, check=_no_blank)
    port: int = rule(0, 65535)
    token: str | None = _text(0, 256, null="draw one")
    serve: bool = MISSING


#: ``teacher.kind`` -> the rules of that teacher's keys.
TEACHERS = {"simulated": SimulatedTeacherConfig, "human": HumanTeacherConfig}


@dataclass
class PebbleAugConfig:
    """``recipes/pebble_aug.py``'s configuration: each key's type (values: pebble_aug.yaml)."""

    seed: int = rule(0, 2**31 - 1)  # numpy's seeds: below 2**32, with the offsets added
    arm_name: str = _text(check=_no_blank)
    device: str = _text(1, 64, check=_device)
    run_dir: str = _text(1, 4096, check=_no_blank)  # '' wrote into the working directory
    resume: str | None = _text(1, 4096, null="a fresh start", check=_no_blank)
    skip_finished: bool = MISSING
    overwrite: bool = MISSING
    threads: int | None = rule(1, 1024, null="torch's default")
    teacher: Any = MISSING  # the teacher group (simulated | human): TEACHERS[kind]'s rules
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


# ---------------------------------------------------------------- every key's own rule


def _unwrap(hint) -> tuple[Any, bool]:
    """``(type, nullable)`` of an annotation (``int | None`` -> ``(int, True)``)."""
    if get_origin(hint) in (Union, type(int | None)) and type(None) in get_args(hint):
        (base,) = (a for a in get_args(hint) if a is not type(None))
        return base, True
    return hint, False


def schema_keys(cls: type = PebbleAugConfig, prefix: str = "") -> dict[str, tuple[Any, Rule]]:
    """Every key of ``cls`` (dotted, its dataclasses walked) -> ``(its type, its Rule)``.

    ``teacher`` (``Any``: the group's keys differ per kind) is left out: its keys are
    ``schema_keys(TEACHERS[kind], "teacher.")``.
    """
    keys: dict[str, tuple[Any, Rule]] = {}
    hints = get_type_hints(cls)
    for f in fields(cls):
        hint = hints[f.name]
        if isinstance(hint, type) and is_dataclass(hint):
            keys.update(schema_keys(hint, f"{prefix}{f.name}."))
        elif hint is not Any:
            keys[prefix + f.name] = (hint, f.metadata.get("rule", Rule()))
    return keys


def missing_rules(cls: type = PebbleAugConfig, prefix: str = "") -> list[str]:
    """The keys of ``cls`` whose rule leaves something unbounded (the tests ask for none):
    a number without both bounds, a text without choices or a length, a list without a
    length or its items' rule, a mapping without its entries' rule, a nullable key that
    does not say what null means. A bool's type is its rule."""
    unbounded = []
    for key, (hint, r) in schema_keys(cls, prefix).items():
        base, nullable = _unwrap(hint)
        origin = get_origin(base)
        if nullable and not r.null:
            unbounded.append(key)
        elif base in (int, float):
            if r.low is None or r.high is None:
                unbounded.append(key)
        elif base is str:
            if r.choices is None and r.length is None:
                unbounded.append(key)
        elif origin is list:
            items = r.items
            if r.length is None or items is None or items.low is None or items.high is None:
                unbounded.append(key)
        elif origin is dict:
            if r.entries is None:
                unbounded.append(key)
        elif base is not bool:
            unbounded.append(key)
    return unbounded


def _number(value) -> str:
    if isinstance(value, int) or (isinstance(value, float) and value.is_integer()):
        return str(int(value))
    return f"{value:g}"


def _words(base, r: Rule) -> str:
    """What a key of type ``base`` and rule ``r`` must be, in words."""
    origin = get_origin(base)
    if base is bool:
        return "true or false"
    if base in (int, float):
        bounds = []
        if r.low is not None:
            bounds.append(f"{'>' if r.open_low else '>='} {_number(r.low)}")
        if r.high is not None:
            bounds.append(f"<= {_number(r.high)}")
        what = "an integer" if base is int else "a finite number"
        return " ".join([what, " and ".join(bounds)]).strip()
    if base is str:
        if r.choices is not None:
            return f"one of {list(r.choices)}"
        low, high = r.length or (0, None)
        return f"a text of {low} to {high} characters"
    if origin is list:
        (item,) = get_args(base)
        low, high = r.length
        return f"a list of {low} to {high} items, each {_words(item, r.items or Rule())}"
    if origin is dict:
        return f"a mapping: {r.entries}"
    return f"a {base}"


def _ray_entry(value) -> bool:
    if value is None or isinstance(value, bool | str):
        return True
    if isinstance(value, int):
        return value >= 0
    if isinstance(value, float):
        return math.isfinite(value) and value >= 0
    if OmegaConf.is_dict(value) or isinstance(value, dict):
        return all(isinstance(k, str) and _ray_entry(v) for k, v in value.items())
    if OmegaConf.is_list(value) or isinstance(value, list):  # e.g. a runtime_env's pip list
        return all(_ray_entry(v) for v in value)
    return False


def _accepts(value, base, r: Rule) -> bool:
    origin = get_origin(base)
    if base is bool:
        return isinstance(value, bool)
    if base in (int, float):
        if isinstance(value, bool) or not isinstance(value, int | float):
            return False
        if base is int and not isinstance(value, int):
            return False
        if isinstance(value, float) and not math.isfinite(value):
            return False
        if r.low is not None and not (value > r.low if r.open_low else value >= r.low):
            return False
        return r.high is None or value <= r.high
    if base is str:
        if not isinstance(value, str):
            return False
        if r.choices is not None and value not in r.choices:
            return False
        return r.length is None or r.length[0] <= len(value) <= r.length[1]
    if origin is list:
        if not (OmegaConf.is_list(value) or isinstance(value, list | tuple)):
            return False
        (item,) = get_args(base)
        if r.length is not None and not r.length[0] <= len(value) <= r.length[1]:
            return False
        return all(_accepts(v, item, r.items or Rule()) for v in value)
    if origin is dict:
        return (OmegaConf.is_dict(value) or isinstance(value, dict)) and _ray_entry(value)
    return False


def check_key(key: str, value, hint, r: Rule) -> None:
    """Refuse ``value`` unless it is of type ``hint`` and follows ``r``, naming ``key``."""
    base, nullable = _unwrap(hint)
    if value is None and nullable:
        return
    refused = None if _accepts(value, base, r) else _words(base, r)
    if refused is None and r.check is not None:
        refused = r.check(value)
    if refused is not None:
        null = f"null ({r.null}) or " if nullable else ""
        if OmegaConf.is_config(value):
            value = OmegaConf.to_object(value)
        huge = isinstance(value, int) and value.bit_length() > 256  # repr: 4300 digits at most
        shown = f"an integer of {value.bit_length()} bits" if huge else repr(value)[:80]
        raise ValueError(f"{key} must be {null}{refused}, got {shown}.")


#: Every key that takes one of a few values, and those values (from the fields' rules).
CHOICES = {
    key: r.choices
    for cls, prefix in ((PebbleAugConfig, ""), *((t, "teacher.") for t in TEACHERS.values()))
    for key, (_, r) in schema_keys(cls, prefix).items()
    if r.choices is not None
}
CHOICES["teacher.kind"] = tuple(TEACHERS)


def validate_config(cfg: DictConfig) -> None:
    """Refuse a bad configuration before any work, naming the key (and the rule it breaks):
    every key's own rule (its field's :class:`Rule`), then :func:`cross_key_rules`."""
    kind = OmegaConf.select(cfg, "teacher.kind", default=None)
    if kind not in TEACHERS:
        raise ValueError(f"teacher.kind must be one of {list(TEACHERS)}, got {kind!r}.")
    teacher = TEACHERS[kind]
    # a preset may set another kind's keys (demo.yaml's teacher.preset with teacher=human):
    # ignored; a key of no teacher is refused
    known = {f.name for t in TEACHERS.values() for f in fields(t)}
    unknown = sorted(set(cfg.teacher.keys()) - known)
    if unknown:
        raise ValueError(
            f"teacher.{unknown[0]} is not a key of teacher={kind} "
            f"(its keys: {', '.join(f.name for f in fields(teacher))})."
        )
    keys = {**schema_keys(), **schema_keys(teacher, "teacher.")}
    for key, (hint, r) in keys.items():
        check_key(key, OmegaConf.select(cfg, key, default=None), hint, r)
    cross_key_rules(cfg)


# ----------------------------------------------------------------- rules across keys


def frame_bytes(cfg: DictConfig) -> int:
    """Bytes of one stored frame (uint8): ``env.size`` squared, channels, ``env.frame_stack``."""
    return cfg.env.size**2 * (1 if cfg.env.grayscale else 3) * cfg.env.frame_stack


def available_memory() -> tuple[int | None, int | None]:
    """``(bytes available now, RAM + swap)``: psutil's if installed, else ``/proc/meminfo``'s,
    else ``os.sysconf``'s; None where unknown. (Linux refuses one allocation larger than
    RAM + swap outright: LazyTensorStorage allocates its whole capacity at once.)"""
    try:
        import psutil

        return psutil.virtual_memory().available, (
            psutil.virtual_memory().total + psutil.swap_memory().total
        )
    except ImportError:
        pass
    try:
        info = {}
        for line in Path("/proc/meminfo").read_text().splitlines():
            name, value = line.split(":", 1)
            info[name] = int(value.split()[0]) * 1024
        return info.get("MemAvailable"), info["MemTotal"] + info.get("SwapTotal", 0)
    except (OSError, ValueError, KeyError, IndexError):
        pass
    try:
        page = os.sysconf("SC_PAGE_SIZE")
        return os.sysconf("SC_AVPHYS_PAGES") * page, os.sysconf("SC_PHYS_PAGES") * page
    except (ValueError, OSError, AttributeError):
        return None, None


def _size(n: float) -> str:
    for unit in ("bytes", "KB", "MB", "GB", "TB", "PB"):
        if n < 1000 or unit == "PB":
            return f"{n:.0f} {unit}" if unit == "bytes" else f"{n:.1f} {unit}"
        n /= 1000
    return ""


def memory_needs(cfg: DictConfig) -> dict[str, tuple[int, int, str]]:
    """Per key: ``(bytes allocated at once, bytes of it the run fills, what they hold)``."""
    frame = frame_bytes(cfg)
    frames = (
        f"frames of {frame} bytes (env.size={cfg.env.size}, "
        f"{1 if cfg.env.grayscale else 3} channel(s), env.frame_stack={cfg.env.frame_stack})"
    )
    step = frame * (2 if cfg.policy.obs == "pixels" else 1) + 512  # + state, action, flags
    size, written = cfg.replay_buffer.size, min(cfg.replay_buffer.size, cfg.collector.total_frames)
    batch = cfg.collector.frames_per_batch * (2 * frame + 512)  # frames before and after
    candidates = cfg.pebble.feedback_per_round * cfg.pebble.large_batch
    pairs = candidates * 2 * cfg.pebble.segment * frame
    # a training batch of pairs as float32, and as many augmented ones
    training = cfg.reward.batch_pairs * 2 * cfg.pebble.segment * frame * 4 * 2
    return {
        "replay_buffer.size": (size * step, written * step, f"{size} steps of {frames}"),
        "collector.frames_per_batch": (batch, batch, f"a batch of twice as many {frames}"),
        "pebble.large_batch": (
            pairs,
            pairs,
            f"pebble.feedback_per_round x pebble.large_batch = {candidates} candidate pairs "
            f"of 2 x pebble.segment={cfg.pebble.segment} {frames}",
        ),
        "reward.batch_pairs": (
            training,
            training,
            f"{cfg.reward.batch_pairs} pairs of 2 x {cfg.pebble.segment} {frames} as float32, "
            "augmented too",
        ),
    }


def free_disk(path: Path) -> tuple[Path, int]:
    """``path``'s nearest existing directory (the run directory does not exist yet) and the
    bytes free there."""
    path = path.absolute()
    while not path.exists() and path != path.parent:
        path = path.parent
    return path, shutil.disk_usage(path).free


def _check_sizes(cfg: DictConfig) -> None:
    """The buffers' sizes against this machine's memory, the labels' against its disk."""
    available, limit = available_memory()
    needs = memory_needs(cfg)
    for key, (allocated, _, what) in needs.items():
        if limit is not None and allocated > limit:
            raise ValueError(
                f"{key}={OmegaConf.select(cfg, key)} needs {_size(allocated)} of memory at once "
                f"({what}); this machine has {_size(limit)} (RAM and swap): lower {key}."
            )
    used = sum(filled for _, filled, _ in needs.values())
    if available is not None and used > available:
        key = max(needs, key=lambda k: needs[k][1])
        raise ValueError(
            f"{key}={OmegaConf.select(cfg, key)} fills {_size(needs[key][1])} of memory "
            f"({needs[key][2]}), {_size(used)} with the rest; {_size(available)} is available "
            f"now: lower {key}."
        )
    if not cfg.reward.learned or not cfg.pebble.max_feedback:
        return
    after = cfg.collector.total_frames - cfg.collector.init_random_frames
    after -= cfg.pebble.unsupervised_frames
    rounds = 0 if after <= 0 else 1 + (after - 1) // cfg.pebble.num_interact
    asked = min(cfg.pebble.max_feedback, rounds * cfg.pebble.feedback_per_round)
    need = asked * 2 * cfg.pebble.segment * (frame_bytes(cfg) + 64)
    where, free = free_disk(Path(cfg.run_dir))
    if need > free:
        raise ValueError(
            f"pebble.max_feedback={cfg.pebble.max_feedback}: the {asked} labelled pairs this run "
            f"can ask for need {_size(need)} on disk (the preference buffer, under run_dir); "
            f"{where} has {_size(free)} free: lower pebble.max_feedback (or pebble.segment)."
        )


def cross_key_rules(cfg: DictConfig) -> None:
    """The rules that tie keys together (each key's own rule has passed)."""
    if cfg.reward.input == "state" and cfg.reward.augment:
        raise ValueError(
            "reward.augment=true augments frames, but reward.input=state reads state vectors: "
            "set reward.augment=false (PEBBLE from states)."
        )
    if cfg.reward.constant is not None and cfg.reward.learned:
        raise ValueError(
            f"reward.constant={cfg.reward.constant} replaces the reward with a constant (a "
            "control with no reward model), but reward.learned=true learns one: set "
            "reward.learned=false."
        )
    if cfg.reward.load is not None:
        if not cfg.reward.learned:
            raise ValueError(
                "reward.load names a learned reward, but reward.learned=false trains on the "
                "true one: leave one of them out."
            )
        if not (Path(cfg.reward.load) / "config.json").is_file():
            raise ValueError(
                f"reward.load={cfg.reward.load} is not a saved reward model (a run's "
                "reward_model/ directory, with its config.json)."
            )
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
    workers = cfg.collector.num_workers
    if cfg.collector.frames_per_batch % workers:
        raise ValueError(
            f"collector.frames_per_batch={cfg.collector.frames_per_batch} must be a multiple of "
            f"collector.num_workers={workers} (each env steps the same number of times)."
        )
    if cfg.collector.backend == "ray":
        require("ray", "ray")  # before any env is built
        ray = cfg.collector.ray
        per = ray.remote.get("num_cpus", 1) or 0
        cpus = ray.init.get("num_cpus") or os.cpu_count() or 1
        if ray.address is None and per * workers > cpus:
            raise ValueError(
                f"collector.num_workers={workers} collectors of collector.ray.remote.num_cpus="
                f"{per} need {per * workers} CPUs; the local Ray instance has {cpus} "
                "(collector.ray.init.num_cpus, or this machine's): they would wait for ever."
            )
    _check_sizes(cfg)


# ------------------------------------------------------------------------- resumes

#: What a resume may change on the command line: how the run goes on, never what it
#: computes. Anything else differing from the run's ``config.yaml`` is refused by name.
RESUME_MAY_CHANGE = (
    "collector.total_frames",  # extends a run (or finishes it where it stands)
    "checkpoint.interval",
    "threads",
    "reward.threads",
    "skip_finished",
    "overwrite",
    # the human teacher's page: where it is served, never what it asks
    "teacher.host",
    "teacher.port",
    "teacher.token",
    "teacher.serve",
    "teacher.timeout_s",
)


def _override_key(override: str) -> str:
    """``"+a.b=1"`` -> ``"a.b"`` (Hydra's ``+``, ``++`` and ``~`` prefixes dropped)."""
    return override.lstrip("+~").split("=", 1)[0]


def _plain(value):
    return OmegaConf.to_container(value, resolve=True) if OmegaConf.is_config(value) else value


def resumed_config(cfg: DictConfig, overrides: list[str]) -> DictConfig:
    """The config a ``resume=`` runs: the run's own ``config.yaml``, with the command
    line's ``overrides`` that :data:`RESUME_MAY_CHANGE` allows.

    A resume continues the run it names: composed defaults never replace what the run was
    started with, and an override that would change what it computes (``seed=7``,
    ``optim.lr=...``, ``reward.precision=...``) is refused, naming each key with the run's
    value. A key this version added since the run was written takes its composed value.

    Args:
        cfg: the config Hydra composed, with ``resume`` set.
        overrides: the command line's overrides (Hydra's ``overrides.task``).

    Raises:
        ValueError: naming every refused key, its value on the command line and the run's.
    """
    run_dir = Path(cfg.resume)
    path = run_dir / "config.yaml"
    if path.is_symlink() or not path.is_file():  # no run there: the recipe says so
        return cfg
    saved = OmegaConf.load(path)
    refused = []
    given = {_override_key(o) for o in overrides}
    for key in sorted(given):
        if key in ("resume", "run_dir") or key.startswith("hydra") or key in RESUME_MAY_CHANGE:
            continue
        new = _plain(OmegaConf.select(cfg, key, default=None))
        old = _plain(OmegaConf.select(saved, key, default=None))
        if new != old:
            refused.append(f"{key}={new} (the run has {old})")
    if refused:
        raise ValueError(
            f"resume={run_dir} continues the run as it was started; the command line "
            f"changes {'; '.join(refused)}. Leave those out (a resume may change only "
            f"{', '.join(RESUME_MAY_CHANGE)}), or start a new run."
        )
    saved.pop("resume", None)
    try:
        resumed = OmegaConf.merge(cfg, saved)
    except Exception as err:  # a key this version no longer has
        raise ValueError(f"{path} does not fit this version's config: {err}") from err
    for key in given & set(RESUME_MAY_CHANGE):
        OmegaConf.update(resumed, key, OmegaConf.select(cfg, key), merge=False)
    resumed.resume = cfg.resume
    resumed.run_dir = str(run_dir)
    return resumed
