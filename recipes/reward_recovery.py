"""Reward recovery in isolation: the reward ensemble with and without the augmentation.

For one domain: collect (once, cached on disk) episodes from a mix of behaviours so that
returns vary; split them into training and held-out episodes; for every seed, feedback
budget and variant (``none``: PEBBLE's reward learning; ``moving`` / ``static``: the
motion-mask augmentation blurring the moving or the unchanged pixels), label uniformly
drawn pairs with the simulated teacher, train the ensemble and measure on held-out data:

* ``heldout_accuracy``, ``goal_accuracy``, ``*_segment``, ``*_step``: the package's
  definitions (``torchrl_pref.evaluation``, the recipe's ``reward/heldout_*`` metrics):
  agreement with the true return on pairs it decides; on pairs where exactly one
  segment reaches the goal, the goal segment ranked first;
* ``pearson_step`` / ``spearman_step``: learned vs true per-step rewards;
  ``pearson_segment`` / ``spearman_segment``: the same for segment returns;
* ablations at one budget: ``moving_sigma3`` (one copy, sigma 3) and ``moving_detached``
  (L_I without gradient through the original segment's rewards);
* ``invariance_<noise|shift|distractor>``: mean |change| of the predicted reward when
  the static background (pixels constant over an episode, which the true reward
  ignores) is perturbed, in units of the predicted reward's std (lower is better).

Every run is a row of ``results.csv``; ``summary.csv`` holds the IQM over seeds and its
95% stratified bootstrap interval (rliable, ``torchrl_pref.aggregate``), and ``*.png`` the
plots; ``from_results=<results.csv>`` rebuilds both from a results file alone::

    python recipes/reward_recovery.py                      # CPU size, MountainCar
    python recipes/reward_recovery.py from_results=docs/data/reward_recovery_mountaincar.csv
    python recipes/reward_recovery.py domain=quadruped_walk device=cuda budgets=[100,500,1000]
"""

from __future__ import annotations

import math
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("SDL_VIDEODRIVER", "dummy")

import hydra
import numpy as np
import torch
from omegaconf import DictConfig, OmegaConf
from tensordict import TensorDict

sys.path.insert(0, str(Path(__file__).resolve().parent))

from torchrl_pref import (
    MotionMaskAugment,
    PreferenceLoss,
    RewardEnsemble,
    RewardTrainer,
    SimulatedTeacher,
    TrajectoryStore,
    ensemble_rewards,
    reward_scores,
    step_scores,
)
from torchrl_pref.aggregate import iqm_interval
from torchrl_pref.behaviours import EnergyPolicy, MetaWorldScriptedPolicy
from torchrl_pref.envs import make_env, seed_everything
from torchrl_pref.exploration import HeldRandomPolicy

#: variant -> (region or None for no augmentation, sigmas or None for cfg.sigmas, gradient
#: of L_I through R(tau)); the last two are ablations of choices the paper leaves open.
VARIANTS = {
    "none": (None, None, True),
    "moving": ("moving", None, True),
    "static": ("static", None, True),
    "moving_sigma3": ("moving", (3.0,), True),
    "moving_detached": ("moving", None, False),
}
PERTURBATIONS = ("noise", "shift", "distractor")


# ---------------------------------------------------------------------------- data


def behaviours(cfg: DictConfig, env, generator: torch.Generator) -> list:
    """Uniform random, held random (several hold lengths) and the task's noisy controller:
    MountainCar's energy pump, Meta-World's scripted expert (which succeeds in 2 of 3
    sweep-into episodes even at noise 2.0, measured: returns 256-2086)."""
    spec = env.action_spec_unbatched
    policies = [HeldRandomPolicy(spec, repeat=1, generator=generator)]
    policies += [HeldRandomPolicy(spec, repeat=r, generator=generator) for r in (5, 20, 50)]
    if cfg.domain == "mountaincar":
        policies += [EnergyPolicy(noise, generator) for noise in (0.5, 1.5)]
    elif cfg.domain == "sweep_into":
        policies += [
            MetaWorldScriptedPolicy("sweep-into-v3", noise, generator) for noise in (0.0, 1.0, 2.0)
        ]
    return policies


def collect(cfg: DictConfig) -> list[TensorDict]:
    """Episodes (pixels, state, action, true reward, goal), cached under ``cache_dir``."""
    name = f"{cfg.domain}_s{cfg.size}_g{int(cfg.grayscale)}_e{cfg.episodes}_seed{cfg.data_seed}.pt"
    path = Path(hydra.utils.to_absolute_path(cfg.cache_dir)) / name
    if path.exists():
        return [TensorDict(e, batch_size=[e["true_reward"].shape[0]]) for e in torch.load(path)]
    env = make_env(cfg.domain, seed=cfg.data_seed, size=cfg.size, grayscale=cfg.grayscale)
    generator = torch.Generator().manual_seed(cfg.data_seed)
    policies = behaviours(cfg, env, generator)
    episodes = []
    start = time.perf_counter()
    for i in range(cfg.episodes):
        rollout = env.rollout(cfg.max_steps, policies[i % len(policies)])
        goal = rollout["next", "terminated"].reshape(-1)
        if ("next", "success") in rollout.keys(True):
            goal = rollout["next", "success"].reshape(-1) > 0
        episode = TensorDict(
            pixels=rollout["next", "pixels"],
            observation=rollout["next", "observation"],
            action=rollout["action"],
            true_reward=rollout["next", "reward"].reshape(-1),
            goal=goal.bool(),
            is_init=rollout["is_init"].reshape(-1),
            batch_size=rollout.batch_size,
        )
        episode["next", "done"] = rollout["next", "done"].reshape(-1)
        episodes.append(episode)
    env.close()
    path.parent.mkdir(parents=True, exist_ok=True)
    torch.save([e.to_dict() for e in episodes], path)
    frames = sum(e.numel() for e in episodes)
    print(f"collected {frames} frames in {time.perf_counter() - start:.0f} s -> {path}")
    return episodes


def make_store(episodes: list[TensorDict]) -> TrajectoryStore:
    store = TrajectoryStore(capacity=sum(e.numel() for e in episodes))
    for episode in episodes:
        episode = episode.clone()
        episode["is_init"][0] = True
        store.extend(episode)
    return store


# ---------------------------------------------------------------------- training


def train(cfg: DictConfig, variant: str, pairs: TensorDict, frame_shape, action_dim, seed: int):
    """The package's reward training: RewardTrainer, B-Pref's per-member orders and stop rule."""
    torch.manual_seed(seed)
    ensemble = RewardEnsemble(frame_shape, action_dim=action_dim, num_members=cfg.members)
    ensemble = ensemble.to(cfg.device)
    if variant not in VARIANTS:
        raise ValueError(f"Unknown variant {variant!r}; expected one of {list(VARIANTS)}.")
    region, sigmas, through = VARIANTS[variant]
    augment = None
    if region is not None:
        augment = MotionMaskAugment(sigmas=tuple(sigmas or cfg.sigmas), region=region)
    loss = PreferenceLoss(
        ensemble, augment=augment, lambda_inv=cfg.lambda_inv, inv_grad_through_original=through
    )
    trainer = RewardTrainer(
        loss,
        torch.optim.Adam(ensemble.parameters(), lr=cfg.lr),
        batch_pairs=cfg.batch_pairs,
        max_epochs=cfg.epochs,
        stop_accuracy=cfg.stop_accuracy,
        seed=seed,
        device=cfg.device,
    )
    metrics = trainer.train(pairs)
    return ensemble.eval(), int(metrics["reward/epochs"])


# -------------------------------------------------------------------- evaluation


def predict(ensemble, pixels: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
    steps = TensorDict(pixels=pixels, action=action, batch_size=pixels.shape[:1])
    return ensemble_rewards(ensemble, steps, chunk=2048)


def static_mask(pixels: torch.Tensor) -> torch.Tensor:
    """Pixels ``[H, W]`` that never change over an episode ``[T, C, H, W]``."""
    return (pixels.amax(0) == pixels.amin(0)).all(0)


def perturb(pixels: torch.Tensor, mask: torch.Tensor, kind: str, generator) -> torch.Tensor:
    """The episode's frames with its static background perturbed (``mask`` pixels only)."""
    frames = pixels.clone().short()
    if kind == "noise":
        noise = torch.randint(-25, 26, frames.shape[1:], generator=generator).short()
        frames = torch.where(mask, frames + noise, frames)
    elif kind == "shift":
        frames = torch.where(mask, frames + 40, frames)
    else:  # distractor: a mid-grey square where the background is static
        size = max(3, pixels.shape[-1] // 10)
        free = torch.nn.functional.max_pool2d((~mask).float()[None, None], size, 1)[0, 0] == 0
        spots = free.nonzero()
        if spots.numel():
            y, x = spots[torch.randint(spots.shape[0], (1,), generator=generator)][0].tolist()
            frames[..., y : y + size, x : x + size] = 128
    return frames.clamp(0, 255).to(torch.uint8)


def evaluate(cfg, ensemble, heldout_pairs, heldout_episodes, generator) -> dict[str, float]:
    """The package's scores (``torchrl_pref.reward_scores``, ``step_scores``) and invariances."""
    scores = reward_scores(ensemble, heldout_pairs)
    out = {
        "heldout_accuracy": scores["accuracy"],
        "goal_accuracy": scores.get("goal_accuracy", math.nan),
        "pearson_segment": scores["pearson_segment"],
        "spearman_segment": scores["spearman_segment"],
    }
    step_learned, step_true = [], []
    changes = {kind: [] for kind in PERTURBATIONS}
    for episode in heldout_episodes:
        r = predict(ensemble, episode["pixels"], episode["action"])
        step_learned.append(r)
        step_true.append(episode["true_reward"])
        mask = static_mask(episode["pixels"])
        for kind in PERTURBATIONS:
            frames = perturb(episode["pixels"], mask, kind, generator)
            changes[kind].append((predict(ensemble, frames, episode["action"]) - r).abs())
    step_learned, step_true = torch.cat(step_learned), torch.cat(step_true)
    out.update(step_scores(step_learned, step_true))
    scale = step_learned.std().clamp_min(1e-8)
    for kind in PERTURBATIONS:
        out[f"invariance_{kind}"] = (torch.cat(changes[kind]).mean() / scale).item()
    return out


# ----------------------------------------------------------------------- reports


def summarise(rows: list[dict], out_dir: Path) -> list[dict]:
    import csv

    skip = ("domain", "variant", "budget", "seed", "epochs", "train_s")
    metrics = [k for k in rows[0] if k not in skip]
    summary = []
    for variant in VARIANTS:
        for budget in sorted({r["budget"] for r in rows}):
            group = [r for r in rows if r["variant"] == variant and r["budget"] == budget]
            if not group:
                continue
            entry = {"variant": variant, "budget": budget, "seeds": len(group)}
            for metric in metrics:
                iqm, low, high = iqm_interval([g[metric] for g in group], reps=5_000)
                entry[metric], entry[f"{metric}_low"], entry[f"{metric}_high"] = iqm, low, high
            summary.append(entry)
    with open(out_dir / "summary.csv", "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(summary[0]))
        writer.writeheader()
        writer.writerows(summary)
    return summary


def plot(summary: list[dict], out_dir: Path, domain: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    panels = [
        ("heldout_accuracy", "held-out preference accuracy"),
        ("goal_accuracy", "goal pairs ranked right"),
        ("spearman_step", "Spearman, per-step reward"),
        ("invariance_noise", "reward change, background noise (/std)"),
        ("invariance_shift", "reward change, background shift (/std)"),
        ("invariance_distractor", "reward change, distractor (/std)"),
    ]
    fig, axes = plt.subplots(2, 3, figsize=(13, 7))
    for ax, (metric, title) in zip(axes.flat, panels, strict=True):
        for variant in VARIANTS:
            group = [s for s in summary if s["variant"] == variant]
            if not group:
                continue
            x = [s["budget"] for s in group]
            y = np.array([s[metric] for s in group])
            low = np.nan_to_num(y - np.array([s[f"{metric}_low"] for s in group]))
            high = np.nan_to_num(np.array([s[f"{metric}_high"] for s in group]) - y)
            ax.errorbar(x, y, yerr=[low, high], marker="o", capsize=3, label=variant)
        ax.set_xscale("log")
        ax.set_xlabel("labels")
        ax.set_title(title, fontsize=10)
        ax.grid(alpha=0.3)
    axes.flat[0].legend(title="augmentation")
    fig.suptitle(f"Reward recovery on {domain} (IQM and 95% bootstrap interval over seeds)")
    fig.tight_layout()
    fig.savefig(out_dir / "reward_recovery.png", dpi=110)
    plt.close(fig)


def _number(key: str, text: str) -> float | int:
    return int(float(text)) if key in ("budget", "seed", "epochs") else float(text)


@hydra.main(config_path="config", config_name="reward_recovery", version_base="1.3")
def main(cfg: DictConfig) -> None:
    import csv

    out_dir = Path(hydra.utils.to_absolute_path(cfg.out_dir))
    out_dir.mkdir(parents=True, exist_ok=True)
    if cfg.from_results:  # the summary and plot again from a results.csv, nothing trained
        with open(hydra.utils.to_absolute_path(cfg.from_results)) as f:
            rows = [
                {k: v if k in ("domain", "variant") else _number(k, v) for k, v in row.items()}
                for row in csv.DictReader(f)
            ]
        summary = summarise(rows, out_dir)
        plot(summary, out_dir, rows[0]["domain"])
        print(f"wrote {out_dir / 'summary.csv'} and {out_dir / 'reward_recovery.png'}")
        return
    (out_dir / "config.yaml").write_text(OmegaConf.to_yaml(cfg))
    seed_everything(cfg.data_seed)
    start = time.perf_counter()
    episodes = collect(cfg)
    split = torch.randperm(len(episodes), generator=torch.Generator().manual_seed(cfg.data_seed))
    n_heldout = max(1, int(len(episodes) * cfg.heldout_fraction))
    heldout = [episodes[i] for i in split[:n_heldout].tolist()]
    train_store = make_store([episodes[i] for i in split[n_heldout:].tolist()])
    heldout_store = make_store(heldout)
    frame_shape = tuple(episodes[0]["pixels"].shape[-3:])
    action_dim = episodes[0]["action"].shape[-1] if cfg.use_action else 0
    returns = [e["true_reward"].sum().item() for e in episodes]
    print(
        f"{len(episodes)} episodes ({sum(e.numel() for e in episodes)} frames), returns "
        f"{min(returns):.1f} .. {max(returns):.1f}; {n_heldout} held out"
    )
    heldout_pairs = heldout_store.sample_pairs(
        cfg.heldout_pairs, cfg.segment, torch.Generator().manual_seed(12345)
    )
    rows = []
    results = out_dir / "results.csv"
    for seed in range(cfg.seeds):
        generator = torch.Generator().manual_seed(1000 + seed)
        teacher = SimulatedTeacher.from_preset(cfg.teacher, seed=seed)
        largest = max([*cfg.budgets, cfg.ablation_budget if cfg.ablations else 0])
        pool = train_store.sample_pairs(largest, cfg.segment, generator)
        labels, answered = teacher.label(pool)
        pool["label"] = labels
        runs = [(b, v) for b in cfg.budgets for v in cfg.variants]
        runs += [(cfg.ablation_budget, v) for v in cfg.ablations]
        for budget, variant in runs:
            pairs = pool[:budget][answered[:budget]]
            tic = time.perf_counter()
            ensemble, epochs = train(cfg, variant, pairs, frame_shape, action_dim, seed)
            train_s = time.perf_counter() - tic
            metrics = evaluate(
                cfg, ensemble, heldout_pairs, heldout, torch.Generator().manual_seed(seed)
            )
            row = {"domain": cfg.domain, "variant": variant, "budget": budget, "seed": seed}
            rows.append({**row, **metrics, "epochs": epochs, "train_s": round(train_s, 1)})
            print(
                f"seed {seed} budget {budget:4d} {variant:6s}: "
                f"acc {metrics['heldout_accuracy']:.3f} goal {metrics['goal_accuracy']:.3f} "
                f"spearman {metrics['spearman_step']:.3f} "
                f"inv noise {metrics['invariance_noise']:.3f} ({train_s:.0f} s)",
                flush=True,
            )
            with open(results, "w", newline="") as f:  # every run, as soon as it ends
                writer = csv.DictWriter(f, fieldnames=list(rows[0]))
                writer.writeheader()
                writer.writerows(rows)
    summary = summarise(rows, out_dir)
    plot(summary, out_dir, cfg.domain)
    print(f"done in {time.perf_counter() - start:.0f} s: {results}, {out_dir / 'summary.csv'}")


if __name__ == "__main__":
    main()
