"""PEBBLE with the motion-mask state augmentation, on TorchRL (collector, SACLoss, replay buffer).

Phases, as in PEBBLE (Lee et al., 2021):

1. seed steps with random actions;
2. unsupervised pre-training on the kNN state-entropy intrinsic reward;
3. feedback and SAC: every ``pebble.num_interact`` frames while the feedback budget
   lasts, a ``torchrl_pref.PreferenceRound`` (select queries, the first round
   uniformly; ask the teacher; commit the labels; train the reward ensemble as B-Pref
   does, ``PreferenceLoss`` with ``reward.augment=true`` adding the paper's augmented
   pairs and invariance loss), then ``torchrl_pref.relabel`` rewrites the SAC buffer's
   ``("next", "reward")``; SAC trains on it between rounds.

After the first round the critic is reset and trained for ``optim.reset_updates``
steps, as PEBBLE does (``optim.critic_reset``). The policy sees the
state (``policy.obs=state``, the CPU default) or the pixels (``policy.obs=pixels``: a
DrQ encoder outside ``SACLoss``, random shifts); the reward model always sees pixels. Run::

    python recipes/pebble_aug.py collector.total_frames=20000 reward.augment=false
"""

from __future__ import annotations

import logging
import math
import os
import shutil
import signal
import sys
import time
from contextlib import ExitStack
from dataclasses import asdict, dataclass, field
from pathlib import Path

# Headless rendering, chosen before MuJoCo or pygame is imported (wandb's mode: make_logger).
os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("SDL_VIDEODRIVER", "dummy")

import hydra
import torch
import tqdm
from omegaconf import DictConfig, OmegaConf
from tensordict import TensorDictBase
from torchrl._utils import timeit

sys.path.insert(0, str(Path(__file__).resolve().parent))

from report import describe_run, read_summary, record_evaluation, write_summary
from schema import resumed_config, validate_config
from utils import (
    episode_length,
    load_reward,
    log_metrics,
    logger_state,
    make_checkpoints,
    make_collector,
    make_entropy_encoder,
    make_environment,
    make_logger,
    make_loss_module,
    make_preference_buffer,
    make_preference_round,
    make_qvalue,
    make_replay_buffer,
    make_reward_model,
    make_reward_trainer,
    make_sac_agent,
    make_sac_optimizer,
    make_teacher,
    make_training_environment,
    make_trajectory_store,
    reads_frames,
    record_eval_video,
    refuse_links_in_run,
    reward_frame,
    reward_input,
    start_fresh,
)

from torchrl_pref import ensemble_rewards, relabel, reward_scores
from torchrl_pref.checkpoints import rng_state, set_rng_state
from torchrl_pref.data.integrity import refuse_symlinks, safe_write_text
from torchrl_pref.data.steps import (
    attach_policy_frames,
    segment_steps,
    streams_and_steps,
    transitions,
)
from torchrl_pref.envs import TERMINATES_AT_GOAL, seed_everything
from torchrl_pref.feedback import reset_critic
from torchrl_pref.feedback.relabel import check_finite_rewards
from torchrl_pref.modules.precision import cpu_kind, native_bf16, num_threads
from torchrl_pref.objectives.sac import sac_update
from torchrl_pref.record import evaluate_policy
from torchrl_pref.record.video import log_video_file, write_query_clip
from torchrl_pref.transforms.state_entropy import StateEntropyReward

log = logging.getLogger(__name__)


@dataclass
class RunState:
    """The loop's counters and what the summary reports; checkpointed with the rest."""

    frames: int = 0
    last_round: int = 0
    next_eval: int = 0
    next_checkpoint: int = 0
    episode_returns: list[float] = field(default_factory=list)
    best_eval: float | None = None
    eval_after_pretraining: float | None = None
    reward_heldout: dict[str, float] = field(default_factory=dict)
    reward_stats: tuple[float, float] | None = None
    reward_train_s: float = 0.0
    critic_was_reset: bool = False
    # what reward.precision=auto resolved to on the first round: a resume runs the same
    reward_precision: str | None = None
    # the final evaluation, checkpointed before the reward model and the summary are
    # written: a run killed after it finishes from there (nothing evaluated twice)
    final_eval: dict[str, float] | None = None

    def state_dict(self) -> dict:
        return asdict(self)

    def load_state_dict(self, state: dict) -> None:
        for name, value in state.items():
            setattr(self, name, value)


def heldout_scores(cfg, store, ensemble, round_index: int) -> dict[str, float]:
    """``reward/heldout_*``: ``torchrl_pref.reward_scores`` on pairs of held-out episodes.

    The episodes never gave a query (``reward.heldout_every``); the pairs come from their
    own generator, so scoring leaves the run's random streams alone.
    """
    split = "heldout" if cfg.reward.heldout_every else "all"
    generator = torch.Generator().manual_seed(cfg.seed * 1000 + round_index)
    try:
        pairs = store.sample_pairs(cfg.reward.heldout_pairs, cfg.pebble.segment, generator, split)
    except ValueError as err:  # no held-out episode long enough yet
        log.info(f"no held-out reward scores this round: {err}")
        return {}
    scores = reward_scores(ensemble, pairs)
    return {f"reward/heldout_{k}": v for k, v in scores.items() if not math.isnan(v)}


def relabel_replay_buffer(cfg, rb, store, ensemble) -> tuple[float, tuple[float, float]]:
    """``torchrl_pref.relabel`` of the SAC buffer with the run's normalisation: seconds, stats."""
    return relabel(
        rb,
        store,
        ensemble,
        normalise=cfg.reward.normalise,
        nonpositive=cfg.reward.nonpositive,
    )


def new_step_rewards(ensemble, data, inputs, stats) -> torch.Tensor:
    """The learned reward of newly collected steps ``[N]``, as relabelling normalised the
    buffer's; a non-finite one (a diverged model) is refused before any reaches SAC."""
    rewards = ensemble_rewards(ensemble, data, inputs, "action", stats=stats)
    return check_finite_rewards(rewards, "learned rewards of new steps")


def save_query_clips(cfg, queries, round_index: int, logger, frames: int) -> list[Path]:
    """The round's first ``logger.query_videos`` queries as side-by-side mp4 clips.

    Written under ``run_dir/queries``; a wandb logger also gets them as videos, at the
    round's frame.
    """
    paths = []
    for i in range(min(cfg.logger.query_videos, queries.shape[0])):
        label = queries["label"][i].item()
        name = f"round{round_index:03d}_pair{i}_label{label:g}.mp4"
        pixels = queries["segments", "pixels"][i]
        run_dir = Path(cfg.run_dir)
        path = refuse_symlinks(run_dir / "queries" / name, run_dir)  # never through a link
        paths.append(write_query_clip(pixels, path))
    if cfg.logger.backend == "wandb":
        for i, path in enumerate(paths):
            log_video_file(logger, f"queries/pair{i}", path, frames)
    return paths


def finished(run_dir: Path, cfg: DictConfig) -> bool:
    """Whether ``run_dir`` holds a finished run of ``cfg``'s length (its summary says so)."""
    summary = read_summary(run_dir)
    return (
        summary is not None
        and summary.get("final_eval_return") is not None
        and summary["frames"] >= cfg.collector.total_frames
    )


class StopRequest:
    """Turns SIGINT/SIGTERM into a request to checkpoint and stop after the current batch."""

    def __init__(self) -> None:
        self.requested = False
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, self._handle)

    def _handle(self, signum, frame) -> None:
        self.requested = True


def close_on_exit(closing: ExitStack, close, *args) -> None:
    """``close(*args)`` once the run ends, however it ends (a return, a crash, Ctrl-C).

    Left open after a crash, a ``ParallelEnv``'s workers wait on their pipes for a command
    while the interpreter's exit waits for them: the crash would hang. ``close`` must do
    nothing when called again (the normal path closes first); an error in it is logged,
    never raised over the error that ended the run.
    """

    def call() -> None:
        try:
            close(*args)
        except Exception:
            log.exception("closing with %s failed", getattr(close, "__qualname__", close))

    closing.callback(call)


def close_env(env) -> None:
    if not env.is_closed:  # a local collector closes the env it stepped
        env.close()


def resume_precision(cfg: DictConfig, ensemble, precision: str) -> None:
    """The reward nets of a resumed run in the precision the run chose (one per run)."""
    if cfg.reward.precision not in ("auto", precision):
        raise ValueError(
            f"reward.precision={cfg.reward.precision}: {cfg.resume} ran its reward nets in "
            f"{precision}; a resume keeps it (leave reward.precision at auto or {precision})."
        )
    ensemble.set_precision(precision)
    if precision == "bfloat16" and not native_bf16(cfg.device):
        log.warning(
            "%s ran in bfloat16, which %s emulates: the resumed run keeps it, 5-20x slower "
            "in reward training than float32 here",
            cfg.resume,
            cfg.device,
        )


def forget_hydra_files(cfg: DictConfig) -> None:
    """Remove the run directory Hydra made for a run that is refused before it starts.

    Hydra writes its log and composed config (``hydra.run.dir``: ``run_dir/hydra``)
    before the recipe reads the config; a refused config must leave no run directory.
    Only a directory holding nothing but this job's Hydra files goes.
    """
    from hydra.core.hydra_config import HydraConfig

    if not HydraConfig.initialized():
        return
    hydra_dir = Path(HydraConfig.get().runtime.output_dir)
    home = hydra_dir.parent
    ours = {".hydra", f"{HydraConfig.get().job.name}.log"}
    if hydra_dir.name != "hydra" or hydra_dir.is_symlink() or home.is_symlink():
        return
    if {p.name for p in home.iterdir()} == {"hydra"} and {
        p.name for p in hydra_dir.iterdir()
    } <= ours:
        shutil.rmtree(home)


def run_config(cfg: DictConfig, overrides: list[str]) -> DictConfig:
    """The config the run runs: a resume's own (``resumed_config``), every key checked
    (``validate_config``), before anything is collected, labelled or written."""
    if cfg.resume:
        cfg = resumed_config(cfg, overrides)
    validate_config(cfg)
    return cfg


# an absolute path: run as a script or imported (the torchrl-pref-pebble command), the same configs
@hydra.main(
    config_path=str(Path(__file__).resolve().parent / "config"),
    config_name="pebble_aug",
    version_base="1.3",
)
def main(cfg: DictConfig) -> None:
    from hydra.core.hydra_config import HydraConfig

    try:
        cfg = run_config(cfg, list(HydraConfig.get().overrides.task))
    except Exception:
        forget_hydra_files(cfg)
        raise
    with ExitStack() as closing:
        train(cfg, closing)


@dataclass
class Run:
    """What a run builds once: envs, the SAC agent, buffers, the reward's parts, counters."""

    cfg: DictConfig
    run_dir: Path
    train_env: object
    eval_env: object
    goal: bool
    policy: object
    encoder: object
    entropy_encoder: object
    entropy_key: tuple[str, str]
    loss: object
    target_updater: object
    optimizer: object
    rb: object
    store: object
    renders: bool
    frame: tuple[str, ...]
    inputs: tuple[str, ...]
    loaded: tuple | None
    ensemble: object
    trainer: object
    buffer: object
    teacher: object
    round_: object
    entropy: StateEntropyReward
    state: RunState
    stateful: dict
    checkpoints: object
    logger: object = None

    def evaluate(self, episodes: int) -> dict[str, float]:
        """The deterministic policy on the true reward (``eval.seed``: the same starts)."""
        return evaluate_policy(self.eval_env, self.policy, episodes, self.goal, self.cfg.eval.seed)

    def sac_batch(self) -> TensorDictBase:
        """A SAC sample; a pixel policy's gets its frame from the trajectory store."""
        batch = self.rb.sample()
        if self.encoder is None:
            return batch
        return attach_policy_frames(batch, self.store, self.frame, self.cfg.device)

    def sac_step(self, batch: TensorDictBase) -> dict[str, float]:
        return sac_update(self.loss, self.optimizer, self.target_updater, batch, self.encoder)

    def checkpoint(self) -> None:
        self.state.reward_precision = self.ensemble.resolved_precision()
        saved = {name: item.state_dict() for name, item in self.stateful.items()}
        if self.logger is not None:
            saved["logger"] = logger_state(self.logger)
        self.checkpoints.save({**saved, "rng": rng_state()}, self.rb, self.store)


def train(cfg: DictConfig, closing: ExitStack) -> None:
    """The run (its config validated), as PEBBLE's phases; each env, the collector and the
    teacher go on ``closing`` once built."""
    if cfg.skip_finished and not cfg.resume and finished(Path(cfg.run_dir), cfg):
        log.info(f"{cfg.run_dir} already finished {cfg.collector.total_frames} frames: skipped")
        return
    if cfg.threads:
        torch.set_num_threads(cfg.threads)  # parallel jobs must not oversubscribe the cores
    seed_everything(cfg.seed)
    run = build_run(cfg, prepare_run_dir(cfg), closing)
    state, teacher, round_ = run.state, run.teacher, run.round_
    start_or_resume(run)
    # written once the run is known to start (a refused resume leaves the old one)
    safe_write_text(run.run_dir / "config.yaml", OmegaConf.to_yaml(cfg), run.run_dir)

    seed_end = cfg.collector.init_random_frames
    pretrain_end = seed_end + cfg.pebble.unsupervised_frames
    collector = make_run_collector(run, closing, seed_end)
    teacher.set_status(f"pre-training; the first queries come at frame {pretrain_end}")
    teacher.set_budget(teacher.counts.asked, cfg.pebble.max_feedback)
    if cfg.teacher.kind == "human":
        log.info(f"labelling page: {teacher.url or 'served apart (teacher.serve=false)'}")
    stop = StopRequest()
    start, start_frames = time.perf_counter(), state.frames
    bar = tqdm.tqdm(total=cfg.collector.total_frames, initial=state.frames, desc="pebble_aug")
    for batch in collector or ():
        streams, data = streams_and_steps(batch)  # [envs, T] and [envs * T], store order
        n = data.numel()
        state.frames += n
        frames = state.frames
        bar.update(n)
        metrics: dict[str, float] = {}

        # ------------------------------------------------ every phase: store the steps
        with timeit("store"):
            store_steps(run, streams, data, frames - n)
        done = data["next", "done"].squeeze(-1)
        if done.any():
            returns = data["next", "episode_reward"].squeeze(-1)[done].tolist()
            state.episode_returns.extend(returns)
            metrics["train/true_return"] = returns[-1]

        # ---------------------------------- 2. end of unsupervised pre-training: its eval
        if frames >= pretrain_end and frames - n < pretrain_end:
            evaluation = run.evaluate(cfg.eval.episodes)
            state.eval_after_pretraining = evaluation["eval/return"]
            record_evaluation(run.run_dir, frames, "after_pretraining", evaluation)
            metrics.update({f"{k}_after_pretraining": v for k, v in evaluation.items()})
            if run.loaded:  # the loaded reward is the first learned one
                reset_critic_once(run)

        # ------------------------------- 3. feedback: a round, then scores and relabel
        budget_left = (
            cfg.reward.learned and not run.loaded and teacher.counts.asked < cfg.pebble.max_feedback
        )
        due = round_.rounds == 0 or frames - state.last_round >= cfg.pebble.num_interact
        if frames >= pretrain_end and budget_left and due:
            with timeit("feedback"), num_threads(cfg.reward.threads):
                metrics.update(feedback_round(run, frames))
            teacher.set_budget(teacher.counts.asked, cfg.pebble.max_feedback)
            teacher.set_status(
                f"collecting experience; the next queries come near frame "
                f"{frames + cfg.pebble.num_interact} of {cfg.collector.total_frames}"
            )
            reset_critic_once(run)  # PEBBLE: after the first round only

        # -------------- SAC: on the state entropy while pre-training, then the learned reward
        if frames >= seed_end:
            with timeit("sac"):
                for _ in range(max(1, int(n * cfg.optim.utd_ratio))):
                    metrics.update(run.sac_step(sac_sample(run, frames < pretrain_end)))

        if frames >= state.next_eval:
            evaluation = run.evaluate(cfg.eval.episodes)
            record_evaluation(run.run_dir, frames, "periodic", evaluation)
            state.best_eval = max(state.best_eval or -math.inf, evaluation["eval/return"])
            metrics.update(evaluation)
            state.next_eval += cfg.eval.interval
        metrics["time/steps_per_s"] = (frames - start_frames) / (time.perf_counter() - start)
        metrics.update(timeit.todict(percall=False, prefix="time"))
        log_metrics(run.logger, metrics, frames)
        bar.set_postfix(labels=teacher.counts.labelled, rounds=round_.rounds)
        if frames >= state.next_checkpoint or stop.requested:
            state.next_checkpoint = frames + cfg.checkpoint.interval
            run.checkpoint()
        if stop.requested:
            log.info(f"stopped at frame {frames}; resume with resume={run.run_dir}")
            break
    bar.close()
    if collector is not None:
        collector.shutdown()
    teacher.set_status("the run has finished")
    teacher.close()
    final = None if stop.requested else finish_run(run)
    close_run(run)
    write_run_summary(run, final, time.perf_counter() - start)


def prepare_run_dir(cfg: DictConfig) -> Path:
    """The run's directory: a resume's own (it must hold a checkpoint), or a fresh one that
    evicts no run's labels unless told to (``overwrite=true``); no link inside it."""
    if cfg.resume:
        cfg.run_dir = str(cfg.resume)
        if not make_checkpoints(cfg, Path(cfg.resume)).exists():
            raise FileNotFoundError(f"resume={cfg.resume}: no checkpoint to resume from there.")
    run_dir = Path(cfg.run_dir)
    refuse_links_in_run(run_dir)  # before anything is written (run_dir itself may be one)
    if not cfg.resume:
        start_fresh(run_dir, cfg.overwrite)
    run_dir.mkdir(parents=True, exist_ok=True)
    return run_dir


def build_run(cfg: DictConfig, run_dir: Path, closing: ExitStack) -> Run:
    """Every part of the run, built in one order (the nets' initial weights depend on it)."""
    train_env = make_training_environment(cfg)
    close_on_exit(closing, close_env, train_env)
    # a state policy reads no frame: its evaluation renders none
    eval_env = make_environment(cfg, seed_offset=1000, pixels=cfg.policy.obs == "pixels")
    close_on_exit(closing, close_env, eval_env)
    policy, actor, qvalue, encoder = make_sac_agent(cfg, train_env)
    entropy_encoder = make_entropy_encoder(cfg, train_env)
    loss, target_updater = make_loss_module(cfg, actor, qvalue)
    optimizer = make_sac_optimizer(cfg, loss, encoder)
    rb, store = make_replay_buffer(cfg), make_trajectory_store(cfg)
    loaded = load_reward(cfg) if cfg.reward.load else None  # SAC on it, no feedback
    ensemble = loaded[0] if loaded else make_reward_model(cfg, train_env)
    trainer = make_reward_trainer(cfg, ensemble)
    buffer, teacher = make_preference_buffer(cfg), make_teacher(cfg)
    close_on_exit(closing, teacher.close)  # the human teacher's page: its server and database
    round_ = make_preference_round(cfg, store, buffer, teacher, trainer)
    entropy = StateEntropyReward(k=cfg.pebble.knn_k, standardise=cfg.pebble.entropy_standardise)
    state = RunState(next_eval=cfg.eval.interval, next_checkpoint=cfg.checkpoint.interval)
    if loaded:
        state.reward_stats = loaded[1]
    # everything a checkpoint holds, saved and restored as one list
    stateful = {
        "loss": loss,
        "optimizer": optimizer,
        "ensemble": ensemble,
        "reward_optimizer": trainer.optimizer,
        "teacher": teacher,
        "round": round_,
        "entropy": entropy,
        "run": state,
    }
    if encoder is not None:
        stateful["encoder"] = encoder
    return Run(
        cfg=cfg,
        run_dir=run_dir,
        train_env=train_env,
        eval_env=eval_env,
        goal=cfg.env.domain in TERMINATES_AT_GOAL,
        policy=policy,
        encoder=encoder,
        entropy_encoder=entropy_encoder,
        entropy_key=("next", "observation") if encoder is None else ("next", "entropy_features"),
        loss=loss,
        target_updater=target_updater,
        optimizer=optimizer,
        rb=rb,
        store=store,
        renders=reads_frames(cfg),  # the ceiling of a state policy renders no frame
        frame=reward_frame(cfg),  # the frame r(s, a) reads; the store keeps it, slot for slot
        inputs=reward_input(cfg),  # that frame, or (reward.input=state) the state beside it
        loaded=loaded,
        ensemble=ensemble,
        trainer=trainer,
        buffer=buffer,
        teacher=teacher,
        round_=round_,
        entropy=entropy,
        state=state,
        stateful=stateful,
        checkpoints=make_checkpoints(cfg, run_dir),
    )


def start_or_resume(run: Run) -> None:
    """A fresh run's logger; or a resume: every stateful part as checkpointed, labels
    committed after the checkpoint trained on (never asked again), the same logger run."""
    cfg, state = run.cfg, run.state
    if not cfg.resume:
        run.logger = make_logger(cfg)
        return
    saved = run.checkpoints.load(run.rb, run.store, trust_legacy=cfg.checkpoint.trust_legacy)
    for name, item in run.stateful.items():
        item.load_state_dict(saved[name])
    set_rng_state(saved["rng"])
    if state.reward_precision is not None:  # one precision per run
        resume_precision(cfg, run.ensemble, state.reward_precision)
    run.logger = make_logger(cfg, saved.get("logger"))  # the same run, wandb's included
    log.info(f"resumed {run.run_dir} at frame {state.frames} ({len(run.buffer)} labels on disk)")
    kept = run.round_.catch_up()
    if kept:  # labels committed after the checkpoint: kept, counted, never asked again
        log.info(f"{kept} labels committed after the checkpoint count towards the budget")
        with num_threads(cfg.reward.threads):
            run.trainer.train(run.buffer)
            after_round(run)


def make_run_collector(run: Run, closing: ExitStack, seed_end: int):
    """The collector for the frames left (None: the run's end, after a late kill)."""
    cfg, state = run.cfg, run.state
    remaining = cfg.collector.total_frames - state.frames
    if remaining <= 0:
        log.info(f"no frame left to collect: {run.run_dir} holds {state.frames}; finishing the run")
        return None
    state.final_eval = None  # a run resumed past its end evaluates its new end
    collector = make_collector(
        cfg,
        run.train_env,
        run.policy,
        total_frames=remaining,
        random_frames=max(0, seed_end - state.frames),
    )
    close_on_exit(closing, collector.shutdown)  # Ray's: its remote collectors and instance
    return collector


def store_steps(run: Run, streams, data, first_step: int) -> None:
    """New steps into the trajectory store (frames) and the SAC buffer, each with its
    reward: the true one (the ceiling), a constant (a control), or the learned one once a
    reward exists (before the first round: relabelled then)."""
    cfg = run.cfg
    if run.renders:  # the frames of queries, relabelling and a pixel policy
        run.store.extend(segment_steps(streams, first_step=first_step, store_frame=run.frame))
    steps = transitions(data, run.frame, run.encoder is not None, run.entropy_encoder)
    if not cfg.reward.learned:  # the ceiling, or a constant reward's control
        reward = steps["true_reward"]
        if cfg.reward.constant is not None:
            reward = torch.full_like(reward, cfg.reward.constant)
        steps["next", "reward"] = reward
    elif run.round_.rounds or run.loaded:
        rewards = new_step_rewards(run.ensemble, data, run.inputs, run.state.reward_stats)
        steps["next", "reward"] = rewards.unsqueeze(-1).to(steps.device)
    run.rb.extend(steps)


def feedback_round(run: Run, frames: int) -> dict[str, float]:
    """PEBBLE's round: queries, the teacher's labels, reward training (``PreferenceRound``),
    then :func:`after_round`; its metrics."""
    cfg, state, teacher, ensemble = run.cfg, run.state, run.teacher, run.ensemble
    k = min(cfg.pebble.feedback_per_round, cfg.pebble.max_feedback - teacher.counts.asked)
    recent = state.episode_returns[-10:] or [0.0]
    result = run.round_(k, sum(recent) / len(recent), episode_length(cfg))
    if result.recovered:
        log.info(f"{result.recovered} answers given while the run was away joined the buffer")
    metrics = dict(result.metrics)
    if state.reward_precision is None and ensemble.resolved_precision():
        # the first training's measurement (or, had no label come, the net's)
        state.reward_precision = ensemble.resolved_precision()
        log.info(
            f"reward nets in {state.reward_precision} "
            f"(reward.precision={cfg.reward.precision}, {cpu_kind()})"
        )
    state.reward_train_s += result.metrics.get("time/reward_train", 0.0)
    rounds = run.round_.rounds
    save_query_clips(cfg, result.queries, rounds - 1, run.logger, frames)
    metrics.update(after_round(run, scores_for_round=rounds))
    return metrics


def after_round(run: Run, scores_for_round: int | None = None) -> dict[str, float]:
    """After the reward trained (a round, or a resume's late labels): its held-out scores
    (for a round), then the SAC buffer relabelled with it; the round's frame noted."""
    state, metrics = run.state, {}
    if len(run.buffer):
        if scores_for_round is not None:
            state.reward_heldout = heldout_scores(
                run.cfg, run.store, run.ensemble, scores_for_round
            )
            metrics.update(state.reward_heldout)
        seconds, state.reward_stats = relabel_replay_buffer(
            run.cfg, run.rb, run.store, run.ensemble
        )
        if scores_for_round is not None:
            metrics["time/relabel"] = seconds
    state.last_round = state.frames
    return metrics


def reset_critic_once(run: Run) -> None:
    """PEBBLE: a fresh critic on the first learned reward, then ``optim.reset_updates``
    steps on it; once a run (``optim.critic_reset``)."""
    cfg, state = run.cfg, run.state
    if not cfg.optim.critic_reset or state.critic_was_reset:
        return
    reset_critic(run.loss, make_qvalue(cfg, run.train_env), run.optimizer)
    state.critic_was_reset = True
    for _ in range(cfg.optim.reset_updates):
        run.sac_step(run.sac_batch())


def sac_sample(run: Run, pretraining: bool) -> TensorDictBase:
    """A SAC batch; while pre-training its reward is the kNN state entropy against every
    state in the buffer (PEBBLE's unsupervised phase)."""
    batch = run.sac_batch()
    if pretraining:
        reference = run.rb.storage.get(slice(None)).get(run.entropy_key)
        intrinsic = run.entropy(batch[run.entropy_key], reference).unsqueeze(-1)
        batch.set(("next", "reward"), intrinsic)
    return batch


def finish_run(run: Run) -> dict[str, float]:
    """The final evaluation (once: a run killed after it keeps it), the checkpoint, then
    the reward model for any TorchRL pipeline (``LearnedReward.load``)."""
    cfg, state = run.cfg, run.state
    if state.final_eval is None:  # else: evaluated before a kill, in the checkpoint
        final = run.evaluate(cfg.eval.final_episodes)
        record_evaluation(run.run_dir, state.frames, "final", final)
        if cfg.eval.video and run.logger is not None:  # after the score: it changes no number
            video = record_eval_video(cfg, run.policy, run.logger, state.frames)
            log.info(f"evaluation video: {video}")
        log_metrics(run.logger, {f"{k}_final": v for k, v in final.items()}, state.frames)
        state.final_eval = final
    run.checkpoint()  # then the reward model and the summary: a resume writes them again
    if cfg.reward.learned and run.round_.rounds:
        run.ensemble.save(run.run_dir / "reward_model", stats=state.reward_stats)
    return state.final_eval


def close_run(run: Run) -> None:
    if not run.train_env.is_closed:  # a local collector closes the env it stepped
        run.train_env.close()
    run.eval_env.close()
    if run.logger is not None:
        run.logger.close()  # wandb: the run finishes (its summary written), a resume reopens it


def write_run_summary(run: Run, final: dict[str, float] | None, wall_s: float) -> None:
    """``summary.yaml`` (``report.write_summary``) and the run described in plain words."""
    cfg, state, teacher = run.cfg, run.state, run.teacher
    times = timeit.todict(percall=False)
    summary = {
        "frames": state.frames,
        "final_eval_return": None if final is None else final["eval/return"],
        "final_eval_success": None if final is None else final.get("eval/success"),
        "final_eval_episodes": cfg.eval.final_episodes,
        "eval_return_after_pretraining": state.eval_after_pretraining,
        "best_eval_return": state.best_eval,
        **{k.replace("reward/", "reward_"): v for k, v in state.reward_heldout.items()},
        "labels": teacher.counts.labelled,
        "asked": teacher.counts.asked,
        "equal_labels": teacher.counts.equal,  # ties: labels that carry no preference
        "wall_s": round(wall_s, 1),
        "reward_train_s": round(state.reward_train_s, 1),
        "feedback_s": round(times.get("feedback", 0.0), 1),
        "sac_s": round(times.get("sac", 0.0), 1),
        **cpu_kind(),
        "reward_precision": run.ensemble.resolved_precision() or "unused",
        "run_dir": str(run.run_dir.resolve()),
    }
    write_summary(run.run_dir, summary)
    log.info("summary: %s", summary)
    log.info("%s", describe_run(summary, cfg))


if __name__ == "__main__":
    main()
