"""PEBBLE with the motion-mask state augmentation, on TorchRL (collector, SACLoss, replay buffer).

Phases, as in PEBBLE (Lee et al., 2021):

1. seed steps with random actions;
2. unsupervised pre-training on the kNN state-entropy intrinsic reward;
3. then, every ``pebble.num_interact`` frames while the feedback budget lasts: select
   queries (the first round uniformly), ask the teacher, train the reward ensemble
   (``PreferenceLoss``; with ``reward.augment=true`` the paper's augmented pairs and
   invariance loss) and relabel the SAC buffer with the learned reward.

The critic is reset after pre-training (``optim.critic_reset``). The policy sees the
state (``policy.obs=state``, the CPU default) or the pixels (``policy.obs=pixels``: a
DrQ encoder outside ``SACLoss``, random shifts); the reward model always sees pixels. Run::

    python recipes/pebble_aug.py collector.total_frames=20000 reward.augment=false
"""

from __future__ import annotations

import math
import os
import signal
import sys
import time
from pathlib import Path

# Headless rendering, chosen before MuJoCo or pygame is imported; never wait on wandb's network.
os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
os.environ.setdefault("WANDB_MODE", "offline" if not os.environ.get("WANDB_API_KEY") else "online")

import hydra
import torch
import tqdm
from omegaconf import DictConfig, OmegaConf
from tensordict import TensorDict

sys.path.insert(0, str(Path(__file__).resolve().parent))

from utils import (
    episode_length,
    evaluate,
    load_checkpoint,
    log_metrics,
    make_collector,
    make_entropy_encoder,
    make_environment,
    make_logger,
    make_loss_module,
    make_preference_buffer,
    make_preference_loss,
    make_replay_buffer,
    make_reward_model,
    make_sac_agent,
    make_sac_optimizers,
    make_selectors,
    make_teacher,
    make_trajectory_store,
    reset_critic,
    rng_state,
    save_checkpoint,
    segment_steps,
    set_rng_state,
    transitions,
)

from torchrl_pref import (
    HumanTeacher,
    SimulatedTeacher,
    member_preference_probs,
    pair_features,
    random_shift,
)
from torchrl_pref.envs import seed_everything
from torchrl_pref.exploration import StateEntropyReward
from torchrl_pref.video import write_query_clip


@torch.no_grad()
def learned_reward(
    ensemble,
    pixels: torch.Tensor,
    action: torch.Tensor,
    stats: tuple[float, float] | None = None,
    chunk: int = 512,
):
    """Ensemble-mean learned reward ``[N, 1]`` of frames ``[N, C, H, W]``.

    With ``stats = (mean, std)`` it is standardised (``reward.normalise``).
    """
    device = next(ensemble.parameters()).device
    out = []
    for start in range(0, pixels.shape[0], chunk):
        a = action[start : start + chunk].to(device) if ensemble.action_dim else None
        out.append(ensemble(pixels[start : start + chunk].to(device), a).mean(-1))
    reward = torch.cat(out).unsqueeze(-1)
    if stats is not None:
        reward = (reward - stats[0]) / stats[1]
    return reward


def relabel(rb, store, ensemble, normalise: bool = False):
    """Rewrite every stored transition's reward; correct once the circular buffers wrapped.

    The SAC buffer keeps no frames: it and the trajectory store have the same capacity
    and receive the same steps in the same order, so slot ``i`` of one is slot ``i`` of
    the other, and the frames are read from the store (one uint8 frame per step in all).

    With ``normalise`` the rewards are standardised over the buffer: a tanh-bounded
    model trained on segment sums can rank segments right with per-step differences
    of a few hundredths, which SAC's entropy bonus drowns. Returns the seconds taken
    and the ``(mean, std)`` used (None without ``normalise``), which new transitions
    then share until the next round.
    """
    if rb.write_count != store.num_written or len(rb) != len(store):
        raise RuntimeError(
            f"the SAC buffer ({rb.write_count} steps written) and the trajectory store "
            f"({store.num_written}) are out of step; they must share capacity and receive "
            "the same steps in the same order."
        )
    start = time.perf_counter()
    # Storage slots [0, len) are exactly the live transitions, wrapped or not. Only the
    # reward column is written: Storage.set of a whole sampled chunk corrupted other
    # entries (observations turned NaN) in torchrl 0.15.
    rewards, steps = rb.storage._storage["reward"], store.storage._storage
    for first in range(0, len(rb), 4096):
        index = torch.arange(first, min(first + 4096, len(rb)))
        rewards[index] = learned_reward(ensemble, steps["pixels"][index], steps["action"][index])
    stats = None
    if normalise:
        live = rewards[: len(rb)]
        stats = (live.mean().item(), live.std().clamp_min(1e-6).item())
        live.sub_(stats[0]).div_(stats[1])
    return time.perf_counter() - start, stats


def feedback_round(cfg, store, ensemble, selector, teacher, buffer, mean_return) -> dict:
    """Select queries, ask the teacher, and commit the answered pairs to the buffer."""
    length = cfg.pebble.segment
    asked_so_far = teacher.counts.asked
    k = min(cfg.pebble.feedback_per_round, cfg.pebble.max_feedback - asked_so_far)
    n_candidates = selector.num_candidates(k)
    segments = store.sample_segments(2 * n_candidates, length)
    candidates = TensorDict(
        segments=segments.reshape(n_candidates, 2, length), batch_size=[n_candidates]
    )
    if selector.reads_probs:
        probs = member_preference_probs(ensemble, candidates.to(cfg.device))
        candidates["member_probs"] = probs.cpu()
    if selector.reads_features:
        candidates["features"] = pair_features(candidates, ("segments", "observation"))
    queries = candidates[selector.select(candidates, k)]
    if isinstance(teacher, SimulatedTeacher):
        teacher.update_thresholds(mean_return, length, episode_length(cfg))
    labels, answered = teacher.label(queries)
    queries["label"] = labels
    teacher.committed(buffer.extend(queries[answered].exclude("member_probs", "features")))
    return queries, {f"feedback/{name}": v for name, v in teacher.counts.as_dict().items()}


def recover_labels(teacher, buffer) -> int:
    """Move answers the teacher holds but the buffer lacks (a killed run, offline labelling)."""
    moved = 0
    while (pairs := teacher.recover()) is not None:
        teacher.committed(buffer.extend(pairs))
        moved += pairs.batch_size[0]
    return moved


def save_query_clips(cfg, queries, round_index: int, logger) -> list[Path]:
    """The round's first ``logger.query_videos`` queries as side-by-side mp4 clips.

    Written under ``run_dir/queries``; a wandb logger also gets them as videos.
    """
    paths = []
    for i in range(min(cfg.logger.query_videos, queries.shape[0])):
        label = queries["label"][i].item()
        name = f"round{round_index:03d}_pair{i}_label{label:g}.mp4"
        pixels = queries["segments", "pixels"][i]
        paths.append(write_query_clip(pixels, Path(cfg.run_dir) / "queries" / name))
    if paths and cfg.logger.backend == "wandb":
        import wandb

        logger.experiment.log(
            {f"queries/pair{i}": wandb.Video(str(p), format="mp4") for i, p in enumerate(paths)}
        )
    return paths


def train_reward(cfg, buffer, pref_loss, optimizer) -> dict:
    """``reward.epochs`` passes over the preference buffer (batches drawn with replacement)."""
    steps = cfg.reward.epochs * math.ceil(len(buffer) / cfg.reward.batch_pairs)
    metrics = {}
    for _ in range(steps):
        out = pref_loss(buffer.sample(cfg.reward.batch_pairs).to(cfg.device))
        optimizer.zero_grad()
        (out["loss_ce"] + out["loss_inv"]).backward()
        optimizer.step()
        metrics = out
    result = {
        "reward/loss_ce": metrics["loss_ce"].item(),
        "reward/loss_inv": metrics["loss_inv"].item(),
        "reward/accuracy": metrics["accuracy"].item(),
    }
    if "accuracy_aug" in metrics:
        result["reward/accuracy_aug"] = metrics["accuracy_aug"].item()
    return result


@torch.no_grad()
def evaluate_reward(cfg, store, ensemble, num_pairs: int) -> dict:
    """Preference accuracy of the learned reward on fresh pairs, against the true reward.

    ``reward/heldout_accuracy``: pairs whose true returns differ by more than 1% of
    their spread; ``reward/heldout_goal_accuracy``: pairs where exactly one segment
    reaches the goal (the flag; sweep-into's success), which should rank first.
    """
    length = cfg.pebble.segment
    segments = store.sample_segments(2 * num_pairs, length).reshape(num_pairs, 2, length)
    true = segments["true_reward"].sum(-1)
    flat = segments.reshape(-1)
    learned = learned_reward(ensemble, flat["pixels"], flat["action"]).cpu()
    learned = learned.reshape(num_pairs, 2, length).sum(-1)
    gap = true[:, 1] - true[:, 0]
    agree = (learned[:, 1] - learned[:, 0]).sign() == gap.sign()
    decided = gap.abs() > 0.01 * (true.max() - true.min()).clamp_min(1e-8)
    out = {}
    if decided.any():
        out["reward/heldout_accuracy"] = agree[decided].float().mean().item()
    goal = segments["goal"].any(-1)
    one_goal = goal[:, 0] != goal[:, 1]
    if one_goal.any():
        ranks_goal_first = (learned[:, 1] > learned[:, 0]) == goal[:, 1]
        out["reward/heldout_goal_accuracy"] = ranks_goal_first[one_goal].float().mean().item()
        out["reward/heldout_goal_pairs"] = int(one_goal.sum())
    return out


def pixel_sac_losses(loss, encoder, batch) -> tuple[torch.Tensor, ...]:
    """SAC's losses for a pixel policy, with the encoder outside ``SACLoss`` (DrQ-v2 style).

    Both frames are randomly shifted; the critic's loss trains the encoder, the actor
    reads detached features, and the target reads the encoder's features without
    gradient.
    """
    net = encoder.module
    batch["embedding"] = net(random_shift(batch["pixels"]))
    with torch.no_grad():
        batch["next", "embedding"] = net(random_shift(batch["next", "pixels"]))
    loss_qvalue, _ = loss.qvalue_v2_loss(batch)
    detached = TensorDict(embedding=batch["embedding"].detach(), batch_size=batch.batch_size)
    loss_actor, metadata = loss.actor_loss(detached)
    loss_alpha = loss.alpha_loss(metadata["log_prob"]).mean()
    return loss_actor, loss_qvalue, loss_alpha


def sac_update(loss, optimizers, target_updater, batch, encoder=None) -> dict:
    if encoder is None:
        out = loss(batch)
        losses = out["loss_actor"], out["loss_qvalue"], out["loss_alpha"]
    else:
        losses = pixel_sac_losses(loss, encoder, batch)
    for optimizer in optimizers.values():
        optimizer.zero_grad()
    sum(losses).backward()
    for optimizer in optimizers.values():
        optimizer.step()
    target_updater.step()
    return {"train/loss_qvalue": losses[1].item(), "train/alpha": loss.log_alpha.exp().item()}


def record_evaluation(run_dir: Path, frames: int, kind: str, evaluation: dict) -> None:
    """Append an evaluation to ``run_dir/evaluations.csv``, whatever the logger backend.

    The learning-curve plots read this file (``recipes/learning_curves.py``).
    """
    path = run_dir / "evaluations.csv"
    new = not path.exists()
    with open(path, "a") as f:
        if new:
            f.write("frames,kind,return,success\n")
        success = evaluation.get("eval/success", "")
        f.write(f"{frames},{kind},{evaluation['eval/return']},{success}\n")


class StopRequest:
    """Turns SIGINT/SIGTERM into a request to checkpoint and stop after the current batch."""

    def __init__(self) -> None:
        self.requested = False
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, self._handle)

    def _handle(self, signum, frame) -> None:
        self.requested = True


@hydra.main(config_path="config", config_name="pebble_aug", version_base="1.3")
def main(cfg: DictConfig) -> None:
    seed_everything(cfg.seed)
    if cfg.resume:
        cfg.run_dir = str(cfg.resume)
    run_dir = Path(cfg.run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    (run_dir / "config.yaml").write_text(OmegaConf.to_yaml(cfg))
    train_env, eval_env = make_environment(cfg), make_environment(cfg, seed_offset=1000)
    policy, actor, qvalue, encoder = make_sac_agent(cfg, train_env)
    entropy_encoder = make_entropy_encoder(cfg, train_env)
    entropy_key = ("next", "observation") if encoder is None else ("next", "entropy_features")
    loss, target_updater = make_loss_module(cfg, actor, qvalue)
    optimizers = make_sac_optimizers(cfg, loss, encoder)
    rb, store = make_replay_buffer(cfg), make_trajectory_store(cfg)
    ensemble = make_reward_model(cfg, train_env)
    pref_loss = make_preference_loss(cfg, ensemble)
    reward_optim = torch.optim.Adam(ensemble.parameters(), lr=cfg.reward.lr)
    buffer, teacher = make_preference_buffer(cfg), make_teacher(cfg)
    first_selector, selector = make_selectors(cfg)
    entropy = StateEntropyReward(k=cfg.pebble.knn_k, standardise=cfg.pebble.entropy_standardise)
    logger = make_logger(cfg)

    loop = {
        "frames": 0,
        "rounds": 0,
        "last_round": 0,
        "next_eval": cfg.eval.interval,
        "next_checkpoint": cfg.checkpoint.interval,
        "episode_returns": [],
        "best_eval": None,
        "eval_after_pretraining": None,
        "reward_heldout": {},
        "reward_stats": None,
    }
    if cfg.resume:
        saved = load_checkpoint(run_dir, rb, store)
        loss.load_state_dict(saved["loss"])
        if encoder is not None:
            encoder.load_state_dict(saved["encoder"])
        for name, optimizer in optimizers.items():
            optimizer.load_state_dict(saved["optimizers"][name])
        ensemble.load_state_dict(saved["ensemble"])
        reward_optim.load_state_dict(saved["reward_optim"])
        teacher.load_state_dict(saved["teacher"])
        first_selector.generator.set_state(saved["selector_generator"])
        entropy.mean, entropy.std = saved["entropy"]
        loop = saved["loop"]
        set_rng_state(saved["rng"])
        print(f"resumed {run_dir} at frame {loop['frames']} ({len(buffer)} labels on disk)")

    def checkpoint() -> None:
        state = {
            "loss": loss.state_dict(),
            "encoder": None if encoder is None else encoder.state_dict(),
            "optimizers": {name: opt.state_dict() for name, opt in optimizers.items()},
            "ensemble": ensemble.state_dict(),
            "reward_optim": reward_optim.state_dict(),
            "teacher": teacher.state_dict(),
            "selector_generator": first_selector.generator.get_state(),
            "entropy": (entropy.mean, entropy.std),
            "loop": loop,
            "rng": rng_state(),
        }
        save_checkpoint(run_dir, state, rb, store)

    seed_end = cfg.collector.init_random_frames
    pretrain_end = seed_end + cfg.pebble.unsupervised_frames
    remaining = cfg.collector.total_frames - loop["frames"]
    if remaining <= 0:
        print(f"nothing to do: {run_dir} already holds {loop['frames']} frames")
        return
    collector = make_collector(
        cfg,
        train_env,
        policy,
        total_frames=remaining,
        random_frames=max(0, seed_end - loop["frames"]),
    )
    if isinstance(teacher, HumanTeacher):
        teacher.set_status(f"pre-training; the first queries come at frame {pretrain_end}")
        teacher.set_budget(teacher.counts.asked, cfg.pebble.max_feedback)
        print(f"labelling page: {teacher.url or 'served apart (teacher.serve=false)'}")
    stop = StopRequest()
    running = None  # an episode in progress is not carried over a resume
    start = time.perf_counter()
    start_frames = loop["frames"]
    bar = tqdm.tqdm(total=cfg.collector.total_frames, initial=loop["frames"], desc="pebble_aug")
    for data in collector:
        data = data.reshape(-1)
        loop["frames"] += data.numel()
        frames = loop["frames"]
        bar.update(data.numel())
        metrics = {}
        store.extend(segment_steps(data, first_step=frames - data.numel()))
        steps = transitions(data, pixels=encoder is not None, entropy_encoder=entropy_encoder)
        if not cfg.reward.learned:  # the ceiling: SAC on the true reward
            steps["reward"] = steps["true_reward"]
        elif loop["rounds"]:
            steps["reward"] = learned_reward(
                ensemble, data["next", "pixels"], data["action"], loop["reward_stats"]
            ).to(steps.device)
        else:
            steps["reward"] = torch.zeros_like(steps["true_reward"])
        rb.extend(steps)

        # true and learned returns of the episodes that ended in this batch
        rewards, done = data["next", "reward"].squeeze(-1), data["next", "done"].squeeze(-1)
        learned = steps["reward"].squeeze(-1)
        for r, lr, d in zip(rewards.tolist(), learned.tolist(), done.tolist(), strict=True):
            running = (r, lr) if running is None else (running[0] + r, running[1] + lr)
            if d:
                loop["episode_returns"].append(running[0])
                metrics["train/true_return"], metrics["train/learned_return"] = running
                running = None

        if frames >= pretrain_end and frames - data.numel() < pretrain_end:
            evaluation = evaluate(eval_env, policy, cfg.eval.episodes)
            loop["eval_after_pretraining"] = evaluation["eval/return"]
            record_evaluation(run_dir, frames, "after_pretraining", evaluation)
            metrics.update({f"{k}_after_pretraining": v for k, v in evaluation.items()})
            if cfg.optim.critic_reset:
                reset_critic(loss)

        budget_left = cfg.reward.learned and teacher.counts.asked < cfg.pebble.max_feedback
        rounds = loop["rounds"]
        due = rounds == 0 or frames - loop["last_round"] >= cfg.pebble.num_interact
        if frames >= pretrain_end and budget_left and due:
            recovered = recover_labels(teacher, buffer)
            if recovered:
                print(f"{recovered} answers given while the run was away added to the buffer")
            recent = loop["episode_returns"][-10:] or [0.0]
            queries, counts = feedback_round(
                cfg,
                store,
                ensemble,
                first_selector if rounds == 0 else selector,
                teacher,
                buffer,
                sum(recent) / len(recent),
            )
            metrics.update(counts)
            save_query_clips(cfg, queries, rounds, logger)
            if len(buffer):
                tic = time.perf_counter()
                metrics.update(train_reward(cfg, buffer, pref_loss, reward_optim))
                metrics["time/reward_train"] = time.perf_counter() - tic
                heldout = evaluate_reward(cfg, store, ensemble, cfg.reward.heldout_pairs)
                loop["reward_heldout"] = heldout
                metrics.update(heldout)
                seconds, loop["reward_stats"] = relabel(rb, store, ensemble, cfg.reward.normalise)
                metrics["time/relabel"] = seconds
            loop["rounds"], loop["last_round"] = rounds + 1, frames
            if isinstance(teacher, HumanTeacher):
                teacher.set_budget(teacher.counts.asked, cfg.pebble.max_feedback)
                teacher.set_status(
                    f"collecting experience; the next queries come near frame "
                    f"{frames + cfg.pebble.num_interact} of {cfg.collector.total_frames}"
                )

        if frames >= seed_end:
            for _ in range(max(1, int(data.numel() * cfg.optim.utd_ratio))):
                batch = rb.sample()
                if frames < pretrain_end:
                    # a view of the stored states only (not a copy of every frame)
                    reference = rb.storage._storage[entropy_key][: len(rb)]
                    reward = entropy(batch[entropy_key], reference).unsqueeze(-1)
                else:
                    reward = batch["reward"]
                batch.set(("next", "reward"), reward)
                if encoder is not None:  # the frame after the action lives in the store
                    index = batch["index"].cpu()
                    batch["next", "pixels"] = store.storage._storage["pixels"][index].to(cfg.device)
                metrics.update(sac_update(loss, optimizers, target_updater, batch, encoder))

        if frames >= loop["next_eval"]:
            evaluation = evaluate(eval_env, policy, cfg.eval.episodes)
            record_evaluation(run_dir, frames, "periodic", evaluation)
            loop["best_eval"] = max(loop["best_eval"] or -math.inf, evaluation["eval/return"])
            metrics.update(evaluation)
            loop["next_eval"] += cfg.eval.interval
        metrics["time/steps_per_s"] = (frames - start_frames) / (time.perf_counter() - start)
        log_metrics(logger, metrics, frames)
        bar.set_postfix(labels=teacher.counts.labelled, rounds=loop["rounds"])
        if frames >= loop["next_checkpoint"] or stop.requested:
            loop["next_checkpoint"] = frames + cfg.checkpoint.interval
            checkpoint()
        if stop.requested:
            print(f"stopped at frame {frames}; resume with resume={run_dir}")
            break
    bar.close()
    collector.shutdown()
    if isinstance(teacher, HumanTeacher):
        teacher.set_status("the run has finished")
        teacher.close()
    final = None
    if not stop.requested:
        final = evaluate(eval_env, policy, cfg.eval.episodes)
        record_evaluation(run_dir, loop["frames"], "final", final)
        log_metrics(logger, {f"{k}_final": v for k, v in final.items()}, loop["frames"])
        checkpoint()
    summary = {
        "frames": loop["frames"],
        "final_eval_return": None if final is None else final["eval/return"],
        "eval_return_after_pretraining": loop["eval_after_pretraining"],
        "best_eval_return": loop["best_eval"],
        **{k.replace("reward/", "reward_"): v for k, v in loop["reward_heldout"].items()},
        "labels": teacher.counts.labelled,
        "asked": teacher.counts.asked,
        "wall_s": round(time.perf_counter() - start, 1),
        "run_dir": str(run_dir.resolve()),
    }
    (run_dir / "summary.yaml").write_text(OmegaConf.to_yaml(OmegaConf.create(summary)))
    print("summary:", summary)


if __name__ == "__main__":
    main()
