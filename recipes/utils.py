"""Factories of the PEBBLE + augmentation recipe, laid out like TorchRL's sota SAC recipe."""

from __future__ import annotations

import contextlib
import math
import os
from collections.abc import Iterator
from functools import partial
from pathlib import Path
from typing import TYPE_CHECKING

import torch
from omegaconf import DictConfig, OmegaConf
from tensordict import TensorDictBase
from tensordict.nn import NormalParamExtractor, TensorDictModule, TensorDictSequential
from torch import nn
from torchrl.collectors import Collector
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.envs import ExplorationType, ParallelEnv, set_exploration_type
from torchrl.modules import MLP, ProbabilisticActor, TanhNormal, ValueOperator
from torchrl.objectives import SACLoss, SoftUpdate, group_optimizers
from torchrl.record.loggers import get_logger

from torchrl_pref import (
    MotionMaskAugment,
    PixelEncoder,
    PreferenceBuffer,
    PreferenceLoss,
    PreferenceRound,
    RewardEnsemble,
    RewardTrainer,
    SimulatedTeacher,
    Teacher,
    TrajectoryStore,
    make_selector,
)
from torchrl_pref._extras import require
from torchrl_pref.checkpoints import RunCheckpoints
from torchrl_pref.envs import EPISODE_LENGTHS, make_env
from torchrl_pref.feedback.queries import SELECTORS
from torchrl_pref.feedback.reward_trainer import SAMPLINGS
from torchrl_pref.modules.exploration import HeldRandomPolicy, SeedStepsThenPolicy
from torchrl_pref.modules.precision import PRECISIONS, cpu_capability
from torchrl_pref.teachers.simulated import PRESETS
from torchrl_pref.transforms.motion_mask import REGIONS

if TYPE_CHECKING:
    from torchrl.collectors.distributed import RayCollector

# ----------------------------------------------------------------------------- envs


def make_environment(cfg: DictConfig, seed_offset: int = 0, pixels: bool = True):
    """A training (or, with another seed offset, evaluation) env of the configured domain.

    ``RewardSum`` keeps each episode's true return (``episode_reward``); a reset that
    no ``done`` preceded (the switch from seed actions to the policy) starts it anew.
    ``pixels=False`` renders nothing (an evaluation env of a state policy).
    """
    return make_env(**environment_kwargs(cfg, seed_offset, pixels))


def environment_kwargs(cfg: DictConfig, seed_offset: int = 0, pixels: bool = True) -> dict:
    """``make_env``'s arguments for :func:`make_environment`: a remote worker builds its
    env from them (``partial(make_env, **kwargs)`` pickles by reference to the package)."""
    return {
        "domain": cfg.env.domain,
        "seed": cfg.seed + seed_offset,
        "size": cfg.env.size,
        "grayscale": cfg.env.grayscale,
        "frame_stack": cfg.env.frame_stack,
        "fast_render": cfg.env.fast_render,
        "device": cfg.device,  # outputs on the learner's device; rendering stays on the CPU
        "pixels": pixels,
        "episode_reward": True,
    }


def make_training_environment(cfg: DictConfig):
    """The env the collector steps: one, or ``collector.num_workers`` in as many processes.

    With N > 1 it is TorchRL's ``ParallelEnv`` of N copies of :func:`make_environment`
    (env ``i`` seeded ``seed + i``); its batches are ``[N, T]``, one stream per env. With
    ``collector.backend=ray`` the remote workers build theirs: this one gives the specs.
    """
    workers = cfg.collector.num_workers
    if workers == 1 or cfg.collector.backend == "ray":  # Ray's workers build their own
        return make_environment(cfg)
    makers = [partial(make_environment, cfg, seed_offset=i) for i in range(workers)]
    return ParallelEnv(workers, makers, device=cfg.device)


def episode_length(cfg: DictConfig) -> int:
    return EPISODE_LENGTHS[cfg.env.domain]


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
    for key, choices in (
        ("pebble.selector", SELECTORS),
        ("reward.region", REGIONS),
        ("reward.sampling", SAMPLINGS),
        ("reward.precision", PRECISIONS),
        ("policy.obs", ("state", "pixels")),
        ("logger.backend", ("csv", "wandb", "tensorboard", "none")),
        ("teacher.kind", ("simulated", "human")),
    ):
        if OmegaConf.select(cfg, key) not in choices:
            raise ValueError(
                f"{key} must be one of {list(choices)}, got {OmegaConf.select(cfg, key)!r}."
            )
    if cfg.teacher.kind == "simulated" and cfg.teacher.preset not in PRESETS:
        raise ValueError(
            f"teacher.preset must be one of {list(PRESETS)}, got {cfg.teacher.preset!r}."
        )
    if cfg.env.domain not in EPISODE_LENGTHS:
        raise ValueError(
            f"env.domain must be one of {list(EPISODE_LENGTHS)}, got {cfg.env.domain!r}."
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
    if cfg.collector.backend not in ("local", "ray"):
        raise ValueError(
            f"collector.backend must be 'local' or 'ray', got {cfg.collector.backend!r}."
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
    reward_frame(cfg)


# ---------------------------------------------------------------------------- agent


def make_sac_agent(cfg: DictConfig, env):
    """The SAC networks: ``(policy, actor, qvalue, encoder)``.

    ``policy.obs=state``: actor and Q-network read ``observation``; ``encoder`` is None
    and ``policy`` is the actor. ``policy.obs=pixels``: a DrQ encoder maps ``pixels``
    to ``embedding``, which actor and Q-network read; it stays outside ``SACLoss``
    (inside, it would be copied into every Q-network and the target) and
    ``policy`` chains it before the actor, for the collector and the evaluation.
    """
    if cfg.policy.obs not in ("state", "pixels"):
        raise ValueError(f"policy.obs must be 'state' or 'pixels', got {cfg.policy.obs!r}.")
    action_spec = env.action_spec_unbatched
    act_dim = action_spec.shape[-1]
    encoder = None
    if cfg.policy.obs == "pixels":
        frame_shape = tuple(env.observation_spec["pixels"].shape[-3:])
        net = PixelEncoder(frame_shape, feature_dim=cfg.policy.feature_dim)
        encoder = TensorDictModule(net, in_keys=["pixels"], out_keys=["embedding"])
        obs_key, obs_dim = "embedding", cfg.policy.feature_dim
    else:
        obs_key, obs_dim = "observation", env.observation_spec["observation"].shape[-1]
    hidden = list(cfg.policy.hidden)
    actor_net = nn.Sequential(
        MLP(in_features=obs_dim, out_features=2 * act_dim, num_cells=hidden),
        NormalParamExtractor(scale_mapping="biased_softplus_1.0", scale_lb=1e-4),
    )
    actor = ProbabilisticActor(
        TensorDictModule(actor_net, in_keys=[obs_key], out_keys=["loc", "scale"]),
        in_keys=["loc", "scale"],
        spec=action_spec,
        distribution_class=TanhNormal,
        distribution_kwargs={"low": action_spec.space.low, "high": action_spec.space.high},
        default_interaction_type=ExplorationType.RANDOM,
        return_log_prob=False,
    )
    qvalue = make_qvalue(cfg, env)
    policy = actor if encoder is None else TensorDictSequential(encoder, actor)
    policy.to(cfg.device)
    qvalue.to(cfg.device)
    with torch.no_grad():  # materialise shapes once
        td = env.fake_tensordict().to(cfg.device)
        policy(td)
        qvalue(td)
    return policy, actor, qvalue, encoder


def make_qvalue(cfg: DictConfig, env) -> ValueOperator:
    """A Q-network on the policy's input and the action (also what the critic reset builds)."""
    act_dim = env.action_spec_unbatched.shape[-1]
    if cfg.policy.obs == "pixels":
        obs_key, obs_dim = "embedding", cfg.policy.feature_dim
    else:
        obs_key, obs_dim = "observation", env.observation_spec["observation"].shape[-1]
    qvalue = ValueOperator(
        MLP(in_features=obs_dim + act_dim, out_features=1, num_cells=list(cfg.policy.hidden)),
        in_keys=[obs_key, "action"],
    )
    return qvalue.to(cfg.device)


def make_entropy_encoder(cfg: DictConfig, env) -> PixelEncoder | None:
    """The fixed random encoder whose features the state entropy reads (pixel policy)."""
    if cfg.policy.obs != "pixels":
        return None
    generator_state = torch.get_rng_state()
    torch.manual_seed(cfg.seed + 12345)
    encoder = PixelEncoder(tuple(env.observation_spec["pixels"].shape[-3:]))
    torch.set_rng_state(generator_state)
    return encoder.requires_grad_(False).eval().to(cfg.device)


def make_loss_module(cfg: DictConfig, actor, qvalue) -> tuple[SACLoss, SoftUpdate]:
    loss = SACLoss(
        actor_network=actor,
        qvalue_network=qvalue,
        num_qvalue_nets=2,
        loss_function="l2",
        alpha_init=cfg.optim.alpha_init,
        min_alpha=cfg.optim.min_alpha,
        delay_qvalue=True,
    )
    loss.make_value_estimator(gamma=cfg.optim.gamma)
    return loss, SoftUpdate(loss, tau=cfg.optim.tau)


def make_sac_optimizer(
    cfg: DictConfig, loss: SACLoss, encoder: TensorDictModule | None = None
) -> torch.optim.Optimizer:
    """One Adam over actor, critic and temperature (``group_optimizers``); the pixel
    encoder learns with the critic."""
    lr = cfg.optim.lr
    optimizers = [
        torch.optim.Adam(loss.actor_network_params.flatten_keys().values(), lr=lr),
        torch.optim.Adam(critic_parameters(loss), lr=lr),
        torch.optim.Adam([loss.log_alpha], lr=lr),
    ]
    if encoder is not None:
        optimizers.append(torch.optim.Adam(encoder.parameters(), lr=lr))
    return group_optimizers(*optimizers)


def critic_parameters(loss: SACLoss) -> list[torch.Tensor]:
    return list(loss.qvalue_network_params.flatten_keys().values())


def reset_critic(cfg: DictConfig, env, loss: SACLoss, optimizer: torch.optim.Optimizer) -> None:
    """PEBBLE's critic reset: fresh Q-networks, their target, and no optimiser state.

    The fresh networks are initialised exactly as at construction: a new Q-network
    from :func:`make_qvalue` goes through the same ``SACLoss`` construction, and its
    parameters replace the loss's; the target is copied from them; the critic's
    Adam moments are dropped (B-Pref rebuilds the critic's optimiser).
    """
    fresh, _ = make_loss_module(cfg, loss.actor_network, make_qvalue(cfg, env))
    with torch.no_grad():
        loss.qvalue_network_params.update_(fresh.qvalue_network_params.data)
        loss.target_qvalue_network_params.update_(loss.qvalue_network_params.data)
    for param in critic_parameters(loss):
        optimizer.state.pop(param, None)


# ------------------------------------------------------------------------ collection


class SeededCollector:
    """Seed steps with held random actions, then the policy: two TorchRL collectors in turn.

    TorchRL's ``init_random_frames`` draws independent uniform actions; PEBBLE's seed
    steps are those with ``collector.random_action_repeat=1``. Held actions
    (``HeldRandomPolicy``) explore far more in MountainCar.
    """

    def __init__(self, cfg: DictConfig, env, policy, total_frames: int, random_frames: int):
        repeat = cfg.collector.random_action_repeat
        random_frames = min(random_frames, total_frames)
        self._phases = [
            (HeldRandomPolicy(env.action_spec_unbatched, repeat=repeat), random_frames),
            (policy, total_frames - random_frames),
        ]
        self._cfg, self._env = cfg, env
        self._current: Collector | None = None

    def __iter__(self):
        for policy, frames in self._phases:
            if frames <= 0:
                continue
            # Unbounded, stopped here: a collector that reaches its total_frames closes the
            # env, and a closed ParallelEnv restarts its workers (fresh envs, first seeds).
            self._current = Collector(
                self._env,
                policy,
                frames_per_batch=self._cfg.collector.frames_per_batch,
                total_frames=-1,
            )
            collected = 0
            for batch in self._current:
                yield batch
                collected += batch.numel()
                if collected >= frames:
                    break
            self._current.shutdown(close_env=False)  # the next phase steps the same env
            self._current = None

    def shutdown(self) -> None:
        if self._current is not None:
            self._current.shutdown(close_env=False)  # the recipe closes its envs itself


def make_collector(
    cfg: DictConfig, env, policy, total_frames: int | None = None, random_frames: int | None = None
) -> SeededCollector | RayCollector:
    """The collector; a resumed run passes the frames and random frames still to go.

    ``collector.backend=local`` steps ``env`` here (:class:`SeededCollector`);
    ``collector.backend=ray`` runs :func:`make_ray_collector`'s remote collectors.
    """
    total = cfg.collector.total_frames if total_frames is None else total_frames
    seed_frames = cfg.collector.init_random_frames if random_frames is None else random_frames
    if cfg.collector.backend == "ray":
        return make_ray_collector(cfg, env, policy, total, seed_frames)
    return SeededCollector(cfg, env, policy, total_frames=total, random_frames=seed_frames)


def make_ray_collector(
    cfg: DictConfig, env, policy, total_frames: int, random_frames: int
) -> RayCollector:
    """TorchRL's ``RayCollector``: ``collector.num_workers`` remote collectors, one env each.

    Env ``i`` is seeded ``seed + i``, as in ``ParallelEnv``; batches are ``[N, T]`` (sync),
    one stream per env. Each worker keeps its copy of the policy for the whole run (a
    second collector would start fresh envs): the seed steps are its first
    ``random_frames / N`` steps (:class:`SeedStepsThenPolicy`), and the learner's weights
    reach every worker before each batch. Ray connects to ``collector.ray.address``
    (``null``: a local instance, started with ``collector.ray.init``); each worker asks
    for ``collector.ray.remote`` (Ray's actor resources: ``num_cpus``, ``num_gpus``, ...).
    ``env`` only lends its action spec: it is never stepped. With ``device=cuda`` the
    workers' envs and policy copies live on that device too: give each worker a GPU share
    (``collector.ray.remote.num_gpus``).
    """
    require("ray", "ray")
    from torchrl.collectors.distributed import RayCollector

    workers = cfg.collector.num_workers
    seed_policy = HeldRandomPolicy(
        env.action_spec_unbatched, repeat=cfg.collector.random_action_repeat
    )
    seeded = SeedStepsThenPolicy(seed_policy, policy, seed_steps=-(-random_frames // workers))
    # Each env steps in a process of its own (a one-env ParallelEnv inside the worker): Ray
    # runs a collector's calls on a worker thread, and MuJoCo's EGL contexts only render on
    # the thread that made them.
    makers = [
        partial(ParallelEnv, 1, partial(make_env, **environment_kwargs(cfg, i)))
        for i in range(workers)
    ]
    ray_cfg = OmegaConf.to_container(cfg.collector.ray, resolve=True)
    collector = RayCollector(
        makers,
        seeded,
        frames_per_batch=cfg.collector.frames_per_batch,  # split among the workers
        total_frames=total_frames,  # TorchRL's -1 (unbounded) would yield nothing here
        sync=True,
        num_collectors=workers,
        ray_init_config={"address": ray_cfg["address"], **ray_cfg["init"]},
        remote_configs=ray_cfg["remote"],
        update_after_each_batch=True,
        postproc=drop_env_dim,
    )
    collector.update_policy_weights_()
    return collector


def drop_env_dim(batch: TensorDictBase) -> TensorDictBase:
    """``[workers, 1, T]`` (one one-env ``ParallelEnv`` per Ray worker) to ``[workers, T]``."""
    return batch.squeeze(1)


def make_replay_buffer(cfg: DictConfig) -> TensorDictReplayBuffer:
    """SAC transitions (state only); same capacity as the trajectory store, slot for slot."""
    return TensorDictReplayBuffer(
        storage=LazyTensorStorage(cfg.replay_buffer.size, device=cfg.device),
        batch_size=cfg.replay_buffer.batch_size,
    )


def reward_frame(cfg: DictConfig) -> tuple[str, ...]:
    """Where the frame the reward model reads comes from: PEBBLE's ``r(s_t, a_t)`` reads
    the frame before the action (``reward.frame=before``); ``after`` reads the next one."""
    if cfg.reward.frame not in ("before", "after"):
        raise ValueError(f"reward.frame must be 'before' or 'after', got {cfg.reward.frame!r}.")
    return ("pixels",) if cfg.reward.frame == "before" else ("next", "pixels")


# ---------------------------------------------------------------------- reward learning


@contextlib.contextmanager
def reward_threads(cfg: DictConfig) -> Iterator[None]:
    """Torch threads ``reward.threads`` while the reward model trains and scores.

    Its convolutions run 1.65x faster on two threads than on one (2-core AMD EPYC,
    AVX2), where SAC's small MLPs and the collector ran slower on two: each phase gets
    the threads that pay.
    """
    before = torch.get_num_threads()
    if cfg.reward.threads:
        torch.set_num_threads(cfg.reward.threads)
    try:
        yield
    finally:
        torch.set_num_threads(before)


def make_reward_model(cfg: DictConfig, env) -> RewardEnsemble:
    frame_shape = tuple(env.observation_spec["pixels"].shape[-3:])
    action_dim = env.action_spec_unbatched.shape[-1] if cfg.reward.use_action else 0
    ensemble = RewardEnsemble(
        frame_shape,
        action_dim=action_dim,
        num_members=cfg.reward.members,
        precision=cfg.reward.precision,
    )
    return ensemble.to(cfg.device)


def make_preference_loss(cfg: DictConfig, ensemble: RewardEnsemble) -> PreferenceLoss:
    augment = None
    if cfg.reward.augment:
        augment = MotionMaskAugment(sigmas=tuple(cfg.reward.sigmas), region=cfg.reward.region)
    return PreferenceLoss(ensemble, augment=augment, lambda_inv=cfg.reward.lambda_inv)


def make_reward_trainer(cfg: DictConfig, ensemble: RewardEnsemble) -> RewardTrainer:
    """B-Pref's reward training: per-member orders, stop at ``reward.stop_accuracy``."""
    return RewardTrainer(
        make_preference_loss(cfg, ensemble),
        torch.optim.Adam(ensemble.parameters(), lr=cfg.reward.lr),
        batch_pairs=cfg.reward.batch_pairs,
        max_epochs=cfg.reward.epochs,
        stop_accuracy=cfg.reward.stop_accuracy,
        sampling=cfg.reward.sampling,
        seed=cfg.seed,
        device=cfg.device,
    )


def make_preference_round(
    cfg: DictConfig, store: TrajectoryStore, buffer: PreferenceBuffer, teacher, trainer
) -> PreferenceRound:
    """PEBBLE's round: the first queries uniform, later ones by ``pebble.selector``."""
    return PreferenceRound(
        store,
        buffer,
        teacher,
        trainer,
        selector=make_selector(cfg.pebble.selector, large_batch=cfg.pebble.large_batch),
        first_selector=make_selector("uniform", seed=cfg.seed),
        segment_length=cfg.pebble.segment,
    )


def make_trajectory_store(cfg: DictConfig) -> TrajectoryStore:
    """Episodes for queries; every ``reward.heldout_every``-th is set aside for the scores."""
    return TrajectoryStore(
        capacity=cfg.replay_buffer.size,
        holdout_every=cfg.reward.heldout_every,
        holdout_offset=cfg.seed,
    )


def make_preference_buffer(cfg: DictConfig) -> PreferenceBuffer:
    path = Path(cfg.run_dir) / "preferences"
    try:
        return PreferenceBuffer(path, capacity=max(cfg.pebble.max_feedback, 1))
    except ValueError as err:
        raise ValueError(
            f"pebble.max_feedback={cfg.pebble.max_feedback} does not match the run's "
            f"preference buffer: {err} Resume with the budget the run was started with."
        ) from err


def make_teacher(cfg: DictConfig) -> Teacher:
    """``teacher=simulated`` (B-Pref presets, the default) or ``teacher=human`` (browser)."""
    t = cfg.teacher
    if t.kind == "human":
        from torchrl_pref import HumanTeacher

        return HumanTeacher(
            Path(cfg.run_dir) / "human",
            timeout_s=t.timeout_s,
            answers_per_query=t.answers_per_query,
            host=t.host,
            port=t.port,
            token=t.token,
            serve=t.serve,
        )
    if t.kind != "simulated":
        raise ValueError(f"teacher.kind must be 'simulated' or 'human', got {t.kind!r}.")
    return SimulatedTeacher.from_preset(t.preset, seed=cfg.seed, equal_threshold=t.equal_threshold)


# -------------------------------------------------------------------------- logging


def make_logger(cfg: DictConfig):
    """TorchRL logger; wandb runs offline unless the user's environment configures it."""
    backend = cfg.logger.backend
    if backend in ("none", "", None):
        return None
    log_dir = str(Path(cfg.run_dir) / "logs")
    kwargs = {}
    if backend == "wandb":
        online = bool(os.environ.get("WANDB_API_KEY")) and os.environ.get("WANDB_MODE") != "offline"
        kwargs = {"offline": not online, "project": cfg.logger.project}
    return get_logger(backend, logger_name=log_dir, experiment_name=cfg.logger.exp_name, **kwargs)


def log_metrics(logger, metrics: dict[str, float], step: int) -> None:
    if logger is None:
        return
    for name, value in metrics.items():
        logger.log_scalar(name, float(value), step=step)


#: Domains whose episodes terminate only at the goal (MountainCar's flag): there, a
#: terminated episode is a success.
TERMINATES_AT_GOAL = ("mountaincar",)


@torch.no_grad()
def evaluate(env, actor, episodes: int, terminates_at_goal: bool = False) -> dict[str, float]:
    """Mean true return and success rate of the deterministic policy over ``episodes``.

    Success is the env's ``success`` flag (Meta-World) or, with ``terminates_at_goal``,
    termination before the time limit (MountainCar's flag).
    """
    returns, successes = [], []
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        for _ in range(episodes):
            rollout = env.rollout(10_000, actor, break_when_any_done=True)
            returns.append(rollout["next", "reward"].sum().item())
            if ("next", "success") in rollout.keys(True):
                successes.append(float(rollout["next", "success"].max() > 0))
            elif terminates_at_goal:
                successes.append(float(rollout["next", "terminated"].any()))
    out = {"eval/return": sum(returns) / len(returns)}
    if successes:
        out["eval/success"] = sum(successes) / len(successes)
    return out


def cpu_kind() -> dict[str, str]:
    """The CPU model and ATen's kernel level, written beside every timing and result."""
    return {"cpu": cpu_model(), "cpu_capability": cpu_capability()}


def cpu_model() -> str:
    """``lscpu``'s model name, written beside every timing and result."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    import platform

    return platform.processor() or platform.machine()


def describe_run(summary: dict, cfg: DictConfig) -> str:
    """What a run reached, in plain words, beside what to compare it with."""
    final, after = summary["final_eval_return"], summary["eval_return_after_pretraining"]
    minutes = summary["wall_s"] / 60
    cpu = f"{summary['cpu']} ({summary.get('cpu_capability', '?')})"
    lines = [
        f"Finished {summary['frames']} frames in {minutes:.1f} min on {cpu}; reward nets in "
        f"{summary.get('reward_precision', '?')}."
    ]
    if final is not None:
        success = summary.get("final_eval_success")
        reached = "" if success is None else f", reaching the goal in {success:.0%} of them"
        teacher = cfg.teacher.get("preset", cfg.teacher.kind)
        reward = (
            f"the reward learned from {summary['labels']} labels (teacher '{teacher}')"
            if cfg.reward.learned
            else "the true reward"
        )
        lines.append(
            f"The final policy, trained on {reward}, scored {final:.1f} on average over "
            f"{cfg.eval.final_episodes} evaluation episodes{reached}."
        )
    if after is not None:
        lines.append(f"Right after unsupervised pre-training it scored {after:.1f}.")
    accuracy = summary.get("reward_heldout_accuracy")
    if accuracy is not None:
        goal = summary.get("reward_heldout_goal_accuracy")
        goal_text = "" if goal is None else f" and {goal:.0%} of those where one reaches the goal"
        lines.append(
            f"On episodes that never gave a query, the learned reward orders {accuracy:.0%} of "
            f"the pairs as the true return does{goal_text}."
        )
    lines += documented_results(cfg)
    lines.append(f"Files: {summary['run_dir']} (summary.yaml, evaluations.csv, queries/, logs/).")
    return "\n".join(lines)


#: The demo sweep's aggregates (``recipes/learning_curves.py``), committed with the docs.
DEMO_AGGREGATES = Path(__file__).resolve().parents[1] / "docs" / "data" / "demo_aggregates.csv"
_ARMS = {
    "aug_moving": "PEBBLE + augmentation",
    "pebble": "PEBBLE",
    "aug_static": "augmentation (static)",
    "sac_true": "SAC on the true reward",
}


def documented_results(cfg: DictConfig, path: Path = DEMO_AGGREGATES) -> list[str]:
    """What docs/results.md measured at the demo's scale, for the same teacher, in one line."""
    demo = OmegaConf.load(Path(__file__).resolve().parent / "config" / "demo.yaml")
    demo_scale = (
        cfg.env.domain == demo.env.domain
        and cfg.collector.total_frames == demo.collector.total_frames
    )
    if not demo_scale or not path.exists():
        return ["Compare with docs/results.md (every arm, several seeds, rliable aggregates)."]
    import csv

    teacher = cfg.teacher.get("preset", cfg.teacher.kind)
    with open(path) as f:
        rows = {row["group"]: row for row in csv.DictReader(f)}
    parts = []
    for arm, name in _ARMS.items():
        row = rows.get(arm if arm == "sac_true" else f"{arm}/{teacher}")  # sac_true: no teacher
        if row:
            parts.append(
                f"{name} {float(row['final_iqm']):.1f} [{float(row['final_low']):.1f}, "
                f"{float(row['final_high']):.1f}], >= 80 in {row['runs_at_80_or_more']} of "
                f"{row['runs']}"
            )
    if not parts:
        return [f"docs/results.md has no demo runs with teacher '{teacher}' to compare with."]
    return [
        f"Measured at this scale (docs/results.md, final eval IQM [95% CI] over seeds, teacher "
        f"'{teacher}'): " + "; ".join(parts) + "."
    ]


# ---------------------------------------------------------------------- checkpoints


def make_checkpoints(cfg: DictConfig, run_dir: Path) -> RunCheckpoints:
    """The run's checkpoints; the replay buffer's reward is relabelled in place."""
    return RunCheckpoints(
        run_dir, cfg.replay_buffer.size, replay_buffer_mutable=[("next", "reward")]
    )
