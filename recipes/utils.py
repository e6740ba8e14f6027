"""Factories of the PEBBLE + augmentation recipe, laid out like TorchRL's sota SAC recipe."""

from __future__ import annotations

import contextlib
import logging
import os
import shutil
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
from torchrl.envs import ExplorationType, ParallelEnv
from torchrl.modules import MLP, ProbabilisticActor, TanhNormal, ValueOperator
from torchrl.objectives import SACLoss, SoftUpdate, group_optimizers
from torchrl.record.loggers import get_logger
from torchrl.record.loggers.wandb import WandbLogger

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
from torchrl_pref.data.integrity import IntegrityError, refuse_links_under, refuse_symlinks
from torchrl_pref.envs import episode_length as domain_episode_length
from torchrl_pref.envs import make_env
from torchrl_pref.feedback import critic_parameters
from torchrl_pref.modules.exploration import HeldRandomPolicy, SeedStepsThenPolicy
from torchrl_pref.record.evaluation import rollout_frames
from torchrl_pref.record.video import log_rollout_video

if TYPE_CHECKING:
    from torchrl.collectors.distributed import RayCollector

log = logging.getLogger(__name__)


def run_home(resume: str | None, run_dir: str | None) -> str:
    """The directory a run lives in (``resume`` if given, else ``run_dir``): where Hydra's
    own files go (``hydra.run.dir``), so nothing lands in ``./outputs``."""
    home = resume or run_dir
    if not home:
        raise ValueError("run_dir must be a non-empty path (got an empty one, and no resume).")
    return str(home)


# resolved as Hydra composes, before the recipe runs: registered at import
if not OmegaConf.has_resolver("run_home"):
    OmegaConf.register_new_resolver("run_home", run_home)

# ----------------------------------------------------------------------------- envs


def make_environment(cfg: DictConfig, seed_offset: int = 0, pixels: bool = True):
    """A training (or, with another seed offset, evaluation) env of the configured domain,
    with each episode's true return so far (``episode_reward``); ``pixels=False`` renders
    nothing (an evaluation env of a state policy)."""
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
        "reflections": cfg.env.reflections,
        "device": cfg.device,  # outputs on the learner's device; rendering stays on the CPU
        "pixels": pixels,
        "episode_reward": True,
        "max_steps": cfg.env.max_steps,
    }


def reads_frames(cfg: DictConfig) -> bool:
    """Whether anything of the run reads a training frame: the learned reward (its
    queries, relabelling and scores) or a pixel policy. The ceiling
    (``reward.learned=false``) of a state policy renders none: SAC on the true reward
    sees states only (quadruped-walk: 0.6 ms a step instead of 2.6 at 64x64)."""
    return bool(cfg.reward.learned) or cfg.policy.obs == "pixels"


def make_training_environment(cfg: DictConfig):
    """The env the collector steps: one, or ``collector.num_workers`` in as many processes.

    With N > 1 it is TorchRL's ``ParallelEnv`` of N copies of :func:`make_environment`
    (env ``i`` seeded ``seed + i``); its batches are ``[N, T]``, one stream per env. With
    ``collector.backend=ray`` the remote workers build theirs: this one gives the specs.
    """
    workers = cfg.collector.num_workers
    pixels = reads_frames(cfg)
    if workers == 1 or cfg.collector.backend == "ray":  # Ray's workers build their own
        return make_environment(cfg, pixels=pixels)
    makers = [partial(make_environment, cfg, seed_offset=i, pixels=pixels) for i in range(workers)]
    return ParallelEnv(workers, makers, device=cfg.device)


def episode_length(cfg: DictConfig) -> int:
    """Steps of a full episode: the domain's, or ``env.max_steps`` if shorter."""
    return domain_episode_length(cfg.env.domain, cfg.env.max_steps)


# ---------------------------------------------------------------------------- agent


def make_sac_agent(cfg: DictConfig, env):
    """The SAC networks: ``(policy, actor, qvalue, encoder)``.

    ``policy.obs=state``: actor and Q-network read ``observation``; ``encoder`` is None
    and ``policy`` is the actor. ``policy.obs=pixels``: a DrQ encoder maps ``pixels``
    to ``embedding``, which actor and Q-network read; it stays outside ``SACLoss``
    (inside, it would be copied into every Q-network and the target) and
    ``policy`` chains it before the actor, for the collector and the evaluation.
    """
    action_spec = env.action_spec_unbatched
    encoder = None
    if cfg.policy.obs == "pixels":
        frame_shape = tuple(env.observation_spec["pixels"].shape[-3:])
        net = PixelEncoder(frame_shape, feature_dim=cfg.policy.feature_dim)
        encoder = TensorDictModule(net, in_keys=["pixels"], out_keys=["embedding"])
    obs_key, obs_dim = policy_input(cfg, env)
    actor_net = nn.Sequential(
        make_mlp(cfg, obs_dim, 2 * action_spec.shape[-1]),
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
    obs_key, obs_dim = policy_input(cfg, env)
    act_dim = env.action_spec_unbatched.shape[-1]
    qvalue = ValueOperator(make_mlp(cfg, obs_dim + act_dim, 1), in_keys=[obs_key, "action"])
    return qvalue.to(cfg.device)


def policy_input(cfg: DictConfig, env) -> tuple[str, int]:
    """The key and width actor and Q-network read: the state, or the encoder's features."""
    if cfg.policy.obs == "pixels":
        return "embedding", cfg.policy.feature_dim
    return "observation", env.observation_spec["observation"].shape[-1]


#: ``policy.activation``: the hidden layers' activation of actor and Q-networks.
ACTIVATIONS = {"relu": nn.ReLU, "tanh": nn.Tanh}


def make_mlp(cfg: DictConfig, in_features: int, out_features: int) -> MLP:
    """TorchRL's ``MLP`` with ``policy.hidden`` cells and ``policy.activation``."""
    return MLP(
        in_features=in_features,
        out_features=out_features,
        num_cells=list(cfg.policy.hidden),
        activation_class=ACTIVATIONS[cfg.policy.activation],
    )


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


# ------------------------------------------------------------------------ collection


def make_collector(
    cfg: DictConfig, env, policy, total_frames: int | None = None, random_frames: int | None = None
) -> Collector | RayCollector:
    """The collector; a resumed run passes the frames and random frames still to go.

    Every backend runs one TorchRL collector whose policy takes the seed steps itself
    (:func:`seed_steps_then`): ``collector.backend=local`` is ``Collector`` on ``env``,
    ``collector.backend=ray`` :func:`make_ray_collector`'s remote collectors.
    """
    total = cfg.collector.total_frames if total_frames is None else total_frames
    seed_frames = cfg.collector.init_random_frames if random_frames is None else random_frames
    if cfg.collector.backend == "ray":
        return make_ray_collector(cfg, env, policy, total, seed_frames)
    seeded = seed_steps_then(cfg, env, policy, seed_frames, envs=cfg.collector.num_workers)
    return Collector(
        env, seeded, frames_per_batch=cfg.collector.frames_per_batch, total_frames=total
    )


def seed_steps_then(cfg: DictConfig, env, policy, random_frames: int, envs: int):
    """``policy`` after ``random_frames`` seed steps of held random actions, shared by
    ``envs`` envs (:class:`SeedStepsThenPolicy`, :class:`HeldRandomPolicy`).

    TorchRL's ``init_random_frames`` draws independent uniform actions; PEBBLE's seed
    steps are those with ``collector.random_action_repeat=1``. Held actions explore far
    more in MountainCar.
    """
    seed = HeldRandomPolicy(env.action_spec_unbatched, repeat=cfg.collector.random_action_repeat)
    return SeedStepsThenPolicy(seed, policy, seed_steps=-(-random_frames // envs))


def make_ray_collector(
    cfg: DictConfig, env, policy, total_frames: int, random_frames: int
) -> RayCollector:
    """TorchRL's ``RayCollector``: ``collector.num_workers`` remote collectors, one env each.

    Env ``i`` is seeded ``seed + i``, as in ``ParallelEnv``; batches are ``[N, T]`` (sync),
    one stream per env. Each worker's policy copy takes its first ``random_frames / N``
    steps as seed steps; the learner's weights reach every worker before each batch.
    Ray connects to ``collector.ray.address`` (``null``: a local instance started with
    ``collector.ray.init``); each worker asks for ``collector.ray.remote`` (Ray's actor
    resources). ``env`` only lends its action spec. With ``device=cuda`` give each worker
    a GPU share (``collector.ray.remote.num_gpus``).
    """
    require("ray", "ray")
    from torchrl.collectors.distributed import RayCollector

    workers = cfg.collector.num_workers
    seeded = seed_steps_then(cfg, env, policy, random_frames, envs=workers)
    # Each env steps in a process of its own (a one-env ParallelEnv inside the worker): Ray
    # runs a collector's calls on a worker thread, and MuJoCo's EGL contexts only render on
    # the thread that made them.
    makers = [
        partial(ParallelEnv, 1, partial(make_env, **environment_kwargs(cfg, i, reads_frames(cfg))))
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
    try:
        collector.update_policy_weights_()
    except BaseException:
        with contextlib.suppress(Exception):  # the error raised is the one to see
            collector.shutdown()  # its remote collectors, and the Ray instance it started
        raise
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
    return ("pixels",) if cfg.reward.frame == "before" else ("next", "pixels")


def reward_input(cfg: DictConfig) -> tuple[str, ...]:
    """What the reward model reads of a collected step: the frame, or the state beside it."""
    frame = reward_frame(cfg)
    return frame if cfg.reward.input == "pixels" else (*frame[:-1], "observation")


# ---------------------------------------------------------------------- reward learning


def load_reward(cfg: DictConfig) -> tuple[RewardEnsemble, tuple[float, float] | None]:
    """``reward.load``'s ensemble and stats, its frames checked against this run's:
    a key of :func:`frame_recipe` that differs is refused by name."""
    from torchrl_pref.modules.reward_file import load_reward_model

    ensemble, stats = load_reward_model(cfg.reward.load, map_location=cfg.device)
    saved, here = ensemble.frame_recipe or {}, frame_recipe(cfg)
    differ = [
        f"{k}: {saved[k]} there, {here[k]} here" for k in here if k in saved and saved[k] != here[k]
    ]
    if differ:
        raise ValueError(
            f"reward.load={cfg.reward.load} was trained on other frames than this run makes "
            f"({'; '.join(differ)}): set the env and reward keys as the run that trained it."
        )
    return ensemble, stats


def make_reward_model(cfg: DictConfig, env) -> RewardEnsemble:
    """CNN members on the frames, or (``reward.input=state``) B-Pref's MLPs on the states."""
    if cfg.reward.input == "state":
        frame_shape = tuple(env.observation_spec["observation"].shape[-1:])
    elif "pixels" in env.observation_spec:
        frame_shape = tuple(env.observation_spec["pixels"].shape[-3:])
    else:  # the ceiling's env renders none (reads_frames): the frames it would have drawn
        channels = (1 if cfg.env.grayscale else 3) * cfg.env.frame_stack
        frame_shape = (channels, cfg.env.size, cfg.env.size)
    action_dim = env.action_spec_unbatched.shape[-1] if cfg.reward.use_action else 0
    ensemble = RewardEnsemble(
        frame_shape,
        action_dim=action_dim,
        num_members=cfg.reward.members,
        precision=cfg.reward.precision,
    )
    ensemble.frame_recipe = frame_recipe(cfg)  # saved with it: LearnedReward checks it
    return ensemble.to(cfg.device)


def frame_recipe(cfg: DictConfig) -> dict:
    """How the frames the reward reads are made: the frame of ``r(s, a)``, the entry,
    and the env settings that draw it."""
    return {
        "frame": cfg.reward.frame,
        "input": cfg.reward.input,
        "domain": cfg.env.domain,
        "size": cfg.env.size,
        "grayscale": cfg.env.grayscale,
        "frame_stack": cfg.env.frame_stack,
        "fast_render": cfg.env.fast_render,
        "reflections": cfg.env.reflections,
    }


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
    run_dir = Path(cfg.run_dir)
    try:  # inside the run: a link at preferences/ (or in it) is refused, never written through
        return PreferenceBuffer(
            run_dir / "preferences", capacity=max(cfg.pebble.max_feedback, 1), root=run_dir
        )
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
    return SimulatedTeacher.from_preset(t.preset, seed=cfg.seed, equal_threshold=t.equal_threshold)


# -------------------------------------------------------------------------- logging


def make_logger(cfg: DictConfig, state_dict: dict | None = None):
    """TorchRL's logger; wandb runs offline unless the user's environment configures it.

    wandb gets the project and the whole resolved config through ``wandb_kwargs`` (what
    TorchRL's ``get_logger`` passes on); ``state_dict`` (a checkpoint's) continues the
    same run: the same wandb run id, the same CSV directory.
    """
    backend = cfg.logger.backend
    if backend in ("none", "", None):
        return None
    log_dir = str(Path(cfg.run_dir) / "logs")
    kwargs = {}
    if backend == "wandb":
        require("recipes", "wandb")
        name = f"{cfg.logger.exp_name}-{cfg.arm_name}"
        kwargs["wandb_kwargs"] = {
            "offline": not wandb_online(),
            "project": cfg.logger.project,
            # the config's own keys (torchrl's package list would replace `env`): the
            # packages go under `runtime`
            "config": {**OmegaConf.to_container(cfg, resolve=True), "runtime": runtime()},
            "log_env_packages": False,
            "name": cfg.logger.name or f"{name}-seed{cfg.seed}",
            "group": cfg.logger.group or name,
            "job_type": cfg.logger.job_type or cfg.teacher.kind,
        }
    exp_name = cfg.logger.exp_name
    if state_dict is not None:  # the run directory may have moved since: log inside it
        state_dict = {**state_dict, "log_dir": log_dir}
        exp_name = state_dict.get("exp_name", exp_name)
    if backend in ("csv", "tensorboard"):  # the name is a directory under run_dir/logs
        experiment = Path(log_dir) / str(exp_name)
        source = "the checkpoint's logger state" if state_dict is not None else "logger.exp_name"
        try:
            refuse_links_under(experiment, cfg.run_dir)
        except ValueError as err:  # absolute, or climbing out with '..'
            raise IntegrityError(
                f"{source} names the experiment {exp_name!r}, which would log outside "
                f"{log_dir} ({err}): refused."
            ) from err
        if experiment.parent != Path(log_dir):
            raise IntegrityError(
                f"{source} names the experiment {exp_name!r}: a name of one directory under "
                f"{log_dir} is expected."
            )
    logger = get_logger(
        backend,
        logger_name=log_dir,
        experiment_name=cfg.logger.exp_name,
        state_dict=state_dict,
        **kwargs,
    )
    if backend == "csv":  # get_logger's mp4 needs torchcodec; run_dir/videos has the mp4s
        logger.experiment.video_format = "pt"
    if backend == "wandb" and state_dict is not None:
        continue_wandb_run(logger, state_dict)
    return logger


def logger_state(logger) -> dict:
    """What a checkpoint keeps of the logger: TorchRL's state, and for wandb the run's
    history step (``_step``), which a resumed offline run continues from, and how often
    the run was resumed (logged as ``resumes`` where each resume starts)."""
    state = logger.state_dict()
    if isinstance(logger, WandbLogger):
        state["wandb_step"] = logger.experiment.step
        state["wandb_resumes"] = getattr(logger, "wandb_resumes", 0)
    return state


def continue_wandb_run(logger, state_dict: dict) -> None:
    """A resumed wandb run's records continue the saved run's: its history from the saved
    ``_step`` (a resumed offline run's own would start at 0 again, and ``wandb sync`` then
    drops or overwrites the first run's rows), its ``define_metric`` records written again
    (TorchRL's logger restores them as already defined, so the resumed files held none,
    and wandb's charts lost their frame axes). ``wandb sync`` uploads the run's offline
    directories in order of start time into the one run of their id.
    """
    # TorchRL re-issues a define_metric for each metric not in these sets when next logged
    logger._defined_step_metrics.clear()
    logger._defined_metrics.clear()
    step = state_dict.get("wandb_step")
    if step:
        resumes = state_dict.get("wandb_resumes", 0) + 1
        logger.experiment.log({"resumes": resumes}, step=step)
        logger.wandb_resumes = resumes


def wandb_online() -> bool:
    """Online as wandb decides it: ``WANDB_MODE`` when set, else whether a key exists
    (``WANDB_API_KEY``, or ``wandb login``'s entry in ``~/.netrc``); offline without one,
    so a run never waits on wandb's network for a login that cannot come."""
    import netrc
    from urllib.parse import urlparse

    mode = os.environ.get("WANDB_MODE")
    if mode:
        return mode in ("online", "run")
    if os.environ.get("WANDB_API_KEY"):
        return True
    host = urlparse(os.environ.get("WANDB_BASE_URL", "https://api.wandb.ai")).hostname
    try:
        return netrc.netrc().authenticators(host) is not None
    except (OSError, netrc.NetrcParseError):
        return False


def runtime() -> dict[str, str]:
    """What ran the run: Python, the platform and the versions of the stack."""
    import platform
    from importlib import metadata

    versions = {}
    for package in ("torchrl-pref", "torch", "torchrl", "tensordict", "numpy", "wandb"):
        try:
            versions[package] = metadata.version(package)
        except metadata.PackageNotFoundError:
            continue
    return {"python": platform.python_version(), "platform": platform.platform(), **versions}


def log_metrics(logger, metrics: dict[str, float], step: int) -> None:
    if logger is None:
        return
    for name, value in metrics.items():
        logger.log_scalar(name, float(value), step=step)


def record_eval_video(cfg: DictConfig, policy, logger, frames: int) -> Path:
    """One deterministic episode on a rendering eval env, as ``run_dir/videos`` mp4 and
    through the logger's ``log_video`` (``eval.video``)."""
    env = make_environment(cfg, seed_offset=1000, pixels=True)
    try:
        pixels = rollout_frames(env, policy, episode_length(cfg), cfg.env.frame_stack)
    finally:
        env.close()
    run_dir = Path(cfg.run_dir)
    path = refuse_symlinks(run_dir / "videos" / f"eval_frame{frames}.mp4", run_dir)
    return log_rollout_video(logger, pixels, "eval/video", frames, path)


# ---------------------------------------------------------------------- checkpoints


#: What the recipe writes inside a run directory; ``overwrite=true`` removes these.
RUN_ENTRIES = (
    "config.yaml",
    "config.yaml.tmp",
    "summary.yaml",
    "summary.yaml.tmp",
    "evaluations.csv",
    "checkpoint",
    "checkpoint.old",
    "checkpoint.tmp",
    "stores",
    "preferences",
    "human",
    "queries",
    "videos",
    "logs",
    "reward_model",
    "reward_model.old",
)
#: Those that say a directory holds a run, whose labels a fresh start would evict.
RUN_MARKERS = ("checkpoint", "checkpoint.old", "preferences", "summary.yaml", "human")
#: The links wandb makes in its directory (``run_dir/logs/wandb``), replaced, never written
#: through: these three, and each run's ``logs/debug-core.log`` (to wandb's cache).
WANDB_LINKS = ("latest-run", "debug.log", "debug-internal.log")


def refuse_links_in_run(run_dir: Path) -> None:
    """Before a run writes anything: no symbolic link at or under any entry it writes.

    A link planted at ``config.yaml``, ``summary.yaml``, ``evaluations.csv``, ``queries/``,
    ``videos/``, ``reward_model/``, a log CSV, a file of ``preferences/`` ... would make the
    run write outside its directory; each is refused by name instead. ``run_dir`` itself,
    or a directory above it, may be a link (a run on another disk). wandb's own links
    (:data:`WANDB_LINKS`) are left to it.

    Raises:
        IntegrityError: naming the first link found.
    """
    run_dir = Path(run_dir)
    wandb = run_dir / "logs" / "wandb"

    def wandbs(link: Path) -> bool:
        if link.parent == wandb:
            return link.name in WANDB_LINKS
        return link.name == "debug-core.log" and link.parent.parent.parent == wandb

    for name in RUN_ENTRIES:
        path = run_dir / name
        if path.exists() or path.is_symlink():
            refuse_links_under(path, run_dir, allowed=wandbs)


def start_fresh(run_dir: Path, overwrite: bool) -> None:
    """A fresh start (no ``resume=``) into ``run_dir``: refused when it holds a run
    (:data:`RUN_MARKERS`), whose labels the new run would evict, unless ``overwrite``,
    which removes what the recipe wrote there (:data:`RUN_ENTRIES`, nothing else) first.

    Raises:
        FileExistsError: naming what the directory holds, and the two ways on.
    """
    run_dir = Path(run_dir)
    held = [n for n in RUN_MARKERS if (run_dir / n).exists() or (run_dir / n).is_symlink()]
    if not held:
        return
    if not overwrite:
        raise FileExistsError(
            f"{run_dir} holds a run ({', '.join(held)}): a fresh start would evict its labels "
            f"and replace its checkpoints. Continue it with resume={run_dir}, or start over "
            "with overwrite=true (which deletes that run's files first)."
        )
    for name in RUN_ENTRIES:
        path = refuse_symlinks(run_dir / name, run_dir)
        if path.is_dir():
            shutil.rmtree(path)
        elif path.exists():
            path.unlink()
    log.info(f"overwrite=true: the run in {run_dir} ({', '.join(held)}) was removed")


def make_checkpoints(cfg: DictConfig, run_dir: Path) -> RunCheckpoints:
    """The run's checkpoints; the replay buffer's reward is relabelled in place."""
    return RunCheckpoints(
        run_dir, cfg.replay_buffer.size, replay_buffer_mutable=[("next", "reward")]
    )
