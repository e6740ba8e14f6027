"""Reward recovery in isolation: the reward ensemble with and without the augmentation.

For one domain: collect (once, cached on disk) episodes from a mix of behaviours so that
returns vary; split them into training and held-out episodes; for every seed, feedback
budget and variant (``none``: PEBBLE's reward learning; ``moving`` / ``static``: the
motion-mask augmentation blurring the moving or the unchanged pixels), label uniformly
drawn pairs with the simulated teacher, train the ensemble and measure on held-out data:

* ``heldout_accuracy``, ``goal_accuracy``, ``*_segment``, ``*_step``: the package's
  definitions (``torchrl_pref.feedback.scores``, the recipe's ``reward/heldout_*`` metrics):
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
95% stratified bootstrap interval (rliable, ``torchrl_pref.studies.aggregate``), and ``*.png`` the
plots; ``from_results=<results.csv>`` rebuilds both from a results file alone::

    python recipes/reward_recovery.py                      # CPU size, MountainCar
    python recipes/reward_recovery.py from_results=docs/data/reward_recovery_sweep_into.csv
    python recipes/reward_recovery.py domain=quadruped_walk device=cuda budgets=[100,500,1000]
"""

from __future__ import annotations

import json
import math
import os
import sys
import time
from collections.abc import Callable
from functools import cache, partial
from pathlib import Path
from typing import NamedTuple

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("SDL_VIDEODRIVER", "dummy")

import hydra
import numpy as np
import torch
from omegaconf import DictConfig, OmegaConf
from tensordict import TensorDict

sys.path.insert(0, str(Path(__file__).resolve().parent))

from report import read_csv, write_csv

from torchrl_pref import (
    MotionMaskAugment,
    PreferenceLoss,
    RewardEnsemble,
    RewardTrainer,
    SimulatedTeacher,
    TrajectoryStore,
    reward_scores,
)
from torchrl_pref.envs import make_env, seed_everything
from torchrl_pref.envs.scenery import colour_background, rollout_with_background
from torchrl_pref.feedback.scores import pair_scores, segment_returns, true_returns
from torchrl_pref.modules.exploration import HeldRandomPolicy
from torchrl_pref.studies import EpisodeCache, episode_record
from torchrl_pref.studies.aggregate import iqm_interval, labels_to_reach
from torchrl_pref.studies.baselines import action_cost_scores
from torchrl_pref.studies.behaviours import EnergyPolicy, LinearPolicy, MetaWorldScriptedPolicy
from torchrl_pref.studies.distractor import (
    PAIRED_VIEWS,
    VIEWS,
    cued_pairs,
    flip_rate,
    heldout_views,
    paired_views,
    with_visible_reward,
)
from torchrl_pref.studies.invariance import invariance_scores
from torchrl_pref.studies.textures import cue_families, luminance, textures
from torchrl_pref.transforms.perturbations import ColourJitter, GaussianBlur, RandomOverlay


class Variant(NamedTuple):
    """One arm of the study: MotionMaskAugment's ``perturbations`` (None: no
    augmentation), its ``sigmas`` (None: ``cfg.sigmas``), the gradient of L_I through
    R(tau), and ``first_frame`` (``"keep"``: the paper's s_0). ``perturbations`` may be
    a function of the frames' ``[C, H, W]`` (a texture bank must match them)."""

    perturbations: dict | Callable[[tuple], dict] | None
    sigmas: tuple | None = None
    through: bool = True
    first_frame: str = "keep"


BLUR, JITTER, OVERLAY = GaussianBlur(), ColourJitter(), RandomOverlay(alpha=0.5)


def replacement(count: int, frame_shape) -> RandomOverlay:
    """The static pixels replaced by one of ``count`` random textures ``frame_shape``
    ``[C, H, W]`` (grey when ``C`` is 1), drawn from a seed no cue family uses."""
    bank = textures(count, frame_shape[-1], seed=99)
    return RandomOverlay(alpha=1.0, textures=luminance(bank) if frame_shape[0] == 1 else bank)


#: ``moving`` is the paper's equation, ``static`` its prose; the ``static_*``
#: perturbations go beyond the paper (a blur keeps colour and low frequencies), and
#: ``*_first`` perturb a segment's first frame too (the paper keeps s_0, which leaves a
#: static cue readable), ``static_replace_first`` swaps the static pixels for random
#: textures that share nothing with any cue (SVEA's overlay at alpha 1);
#: ``moving_sigma3`` / ``moving_detached`` are ablations of choices the paper leaves open.
VARIANTS = {
    "none": Variant(None),
    "moving": Variant({"moving": [BLUR]}),
    "static": Variant({"static": [BLUR]}),
    "static_jitter": Variant({"static": [JITTER]}),
    "static_blur_jitter": Variant({"static": [BLUR, JITTER]}),
    "static_overlay": Variant({"static": [OVERLAY]}),
    "static_first": Variant({"static": [BLUR]}, first_frame="static"),
    "static_blur_jitter_first": Variant({"static": [BLUR, JITTER]}, first_frame="static"),
    "static_overlay_first": Variant({"static": [OVERLAY]}, first_frame="static"),
    "static_replace_first": Variant(
        lambda shape: {"static": [replacement(64, shape)]}, first_frame="static"
    ),
    "moving_sigma3": Variant({"moving": [BLUR]}, sigmas=(3.0,)),
    "moving_detached": Variant({"moving": [BLUR]}, through=False),
}


# ---------------------------------------------------------------------------- data


def behaviours(cfg: DictConfig) -> list[tuple[str, Callable[[torch.Generator], object]]]:
    """(name, generator -> policy) pairs whose episodes span the task's returns.

    Every domain: uniform random and held random actions (holds of 5, 20, 50 steps).
    MountainCar: the energy pump with action noise 0.5 and 1.5. sweep-into: Meta-World's
    scripted expert at noise 0, 1, 2 (measured: it succeeds in 2 of 3 episodes even at
    noise 2.0, returns 256-2086). quadruped-walk: the snapshots of an augmented random
    search on the true reward (``recipes/quadruped_behaviours.py`` writes them to
    ``ars_dir``), from the zero policy to the best.
    """
    env = make_env(cfg.domain, seed=cfg.data_seed, size=8, pixels=False)  # for its action spec
    spec = env.action_spec_unbatched
    env.close()
    out = [("random", lambda g: HeldRandomPolicy(spec, repeat=1, generator=g))]
    for hold in (5, 20, 50):
        out.append((f"held{hold}", lambda g, h=hold: HeldRandomPolicy(spec, repeat=h, generator=g)))
    if cfg.domain == "mountaincar":
        for noise in (0.5, 1.5):
            out.append((f"energy{noise:g}", lambda g, n=noise: EnergyPolicy(n, g)))
    elif cfg.domain == "sweep_into":
        for noise in (0.0, 1.0, 2.0):
            policy = partial(MetaWorldScriptedPolicy, "sweep-into-v3", noise)
            out.append((f"scripted{noise:g}", lambda g, p=policy: p(generator=g)))
    elif cfg.domain == "quadruped_walk":
        directory = Path(hydra.utils.to_absolute_path(cfg.ars_dir))
        table = directory / "snapshots.json"
        if not table.exists():
            raise FileNotFoundError(
                f"ars_dir={cfg.ars_dir}: no ARS snapshots (snapshots.json) there; "
                "write them with `python recipes/quadruped_behaviours.py`."
            )
        for k, snap in enumerate(json.loads(table.read_text())):
            state = torch.load(directory / f"snapshot_{k}.pt", weights_only=True)
            name = f"ars{k}_{snap['mean_return']:.0f}"
            out.append((name, lambda g, st=state: LinearPolicy.from_state_dict(st)))
    return out


def collect(cfg: DictConfig) -> EpisodeCache:
    """``cfg.episodes`` episodes of the behaviours in turn, rendered once into an EpisodeCache.

    Episode ``i`` seeds the env and the behaviour's noise from ``(data_seed, i)``, so a
    collection cut short and resumed holds what an uninterrupted one would.
    """
    made = behaviours(cfg)
    names = [name for name, _ in made]
    directory = Path(hydra.utils.to_absolute_path(cfg.cache_dir))
    directory /= f"{cfg.domain}_s{cfg.size}_g{int(cfg.grayscale)}_seed{cfg.data_seed}"
    config = {
        "domain": cfg.domain,
        "size": cfg.size,
        "grayscale": cfg.grayscale,
        "data_seed": cfg.data_seed,
        "max_steps": cfg.max_steps,
        "behaviours": names,
    }
    cache = EpisodeCache(directory, config)
    if len(cache) >= cfg.episodes:
        return cache
    env = make_env(cfg.domain, seed=cfg.data_seed, size=cfg.size, grayscale=cfg.grayscale)

    def rollout(index: int):
        seed = cfg.data_seed * 100_000 + index
        env.set_seed(seed)
        policy = made[index % len(made)][1](torch.Generator().manual_seed(seed))
        if cfg.domain == "mountaincar":  # one colour behind the car: its mask is its white
            record = episode_record(env.rollout(cfg.max_steps, policy))
            record["background"] = colour_background(record["pixels"]).unsqueeze(-3)
            return record
        return episode_record(rollout_with_background(env, policy, cfg.max_steps))

    start, before = time.perf_counter(), len(cache)
    cache.fill(cfg.episodes, rollout, lambda index: names[index % len(names)])
    env.close()
    frames = sum(cache.infos[i]["steps"] for i in range(before, len(cache)))
    print(f"collected {frames} frames in {time.perf_counter() - start:.0f} s -> {directory}")
    return cache


def make_store(episodes: list[TensorDict]) -> TrajectoryStore:
    store = TrajectoryStore(capacity=sum(e.numel() for e in episodes))
    for episode in episodes:
        episode = episode.clone()
        episode["is_init"][0] = True
        store.extend(episode)
    return store


# ---------------------------------------------------------------------- training


def train(
    cfg: DictConfig,
    variant: str,
    pairs: TensorDict,
    frame_shape,
    action_dim,
    seed: int,
    lambda_inv: float | None = None,
    rule: dict | None = None,
):
    """The package's reward training: RewardTrainer, B-Pref's per-member orders and stop rule.

    ``rule`` (``max_epochs``, ``stop_accuracy``, ``stop_on``) replaces B-Pref's rule of
    ``cfg.epochs`` / ``cfg.stop_accuracy`` (the distractor test's own rule).
    """
    torch.manual_seed(seed)
    ensemble = RewardEnsemble(
        frame_shape, action_dim=action_dim, num_members=cfg.members, precision=cfg.precision
    )
    ensemble = ensemble.to(cfg.device)
    if variant not in VARIANTS:
        raise ValueError(f"Unknown variant {variant!r}; expected one of {list(VARIANTS)}.")
    arm = VARIANTS[variant]
    augment = None
    if arm.perturbations is not None:
        perturbations = arm.perturbations
        if callable(perturbations):
            perturbations = perturbations(tuple(frame_shape))
        augment = MotionMaskAugment(
            sigmas=tuple(arm.sigmas or cfg.sigmas),
            perturbations=perturbations,
            first_frame=arm.first_frame,
        )
    loss = PreferenceLoss(
        ensemble,
        augment=augment,
        lambda_inv=cfg.lambda_inv if lambda_inv is None else lambda_inv,
        inv_grad_through_original=arm.through,
    )
    rule = rule or {"max_epochs": cfg.epochs, "stop_accuracy": cfg.stop_accuracy}
    trainer = RewardTrainer(
        loss,
        torch.optim.Adam(ensemble.parameters(), lr=cfg.lr),
        batch_pairs=cfg.batch_pairs,
        seed=seed,
        device=cfg.device,
        **rule,
    )
    metrics = trainer.train(pairs)
    return ensemble.eval(), int(metrics["reward/epochs"])


# -------------------------------------------------------------------- evaluation


def score_reward(cfg, ensemble, heldout_pairs, heldout_episodes, generator) -> dict[str, float]:
    """The package's scores (``torchrl_pref.reward_scores``, ``step_scores``) and invariances."""
    scores = reward_scores(ensemble, heldout_pairs)
    out = {
        "heldout_accuracy": scores["accuracy"],
        "goal_accuracy": scores.get("goal_accuracy", math.nan),
        "pearson_segment": scores["pearson_segment"],
        "spearman_segment": scores["spearman_segment"],
    }
    episodes = heldout_episodes[: cfg.score_episodes or None]
    out.update(invariance_scores(ensemble, episodes, generator))
    return out


# ----------------------------------------------------------------------- reports


@cache
def _iqm_interval(scores: tuple[float, ...]) -> tuple[float, float, float]:
    # rliable's bootstrap takes seconds per call and the table and the figure ask for the
    # same cells; seeded, so a repeat gives the same numbers.
    return iqm_interval(list(scores), reps=5_000)


def iqm_entries(group: list[dict], metrics: list[str]) -> dict:
    """``metric``, ``metric_low``, ``metric_high``: the IQM over ``group``'s runs and its
    95% stratified bootstrap interval, for each metric."""
    entries = {}
    for metric in metrics:
        iqm, low, high = _iqm_interval(tuple(g[metric] for g in group))
        entries[metric], entries[f"{metric}_low"], entries[f"{metric}_high"] = iqm, low, high
    return entries


def summarise(rows: list[dict], out_dir: Path) -> list[dict]:
    skip = (*TEXT_COLUMNS, "budget", "seed", "epochs", "train_s")
    metrics = [k for k in rows[0] if k not in skip]
    summary = []
    for teacher in sorted({r["teacher"] for r in rows}):
        for variant in VARIANTS:
            for budget in sorted({r["budget"] for r in rows}):
                group = [
                    r
                    for r in rows
                    if (r["teacher"], r["variant"], r["budget"]) == (teacher, variant, budget)
                ]
                if not group:
                    continue
                entry = {"teacher": teacher, "variant": variant, "budget": budget}
                entry["seeds"] = len(group)
                summary.append({**entry, **iqm_entries(group, metrics)})
    write_results(out_dir / "summary.csv", summary)
    reach = labels_to_baseline(rows)
    if reach:
        write_results(out_dir / "labels_to_baseline.csv", reach)
    return summary


def labels_to_baseline(rows: list[dict], metric: str = "heldout_accuracy") -> list[dict]:
    """Per teacher and variant: the labels at which it reaches the baseline's (``none``)
    accuracy at the largest budget, with a 95% stratified bootstrap interval
    (``torchrl_pref.studies.aggregate.labels_to_reach``; ``inf``: not within the budgets).
    Only where every seed has every budget."""
    out = []
    for teacher in sorted({r["teacher"] for r in rows}):
        mine = [r for r in rows if r["teacher"] == teacher and r["variant"] in VARIANTS]
        budgets = sorted({r["budget"] for r in mine if r["variant"] == "none"})
        seeds = sorted({r["seed"] for r in mine})
        table = {(r["variant"], r["budget"], r["seed"]): r[metric] for r in mine}
        if not budgets or any(("none", budgets[-1], s) not in table for s in seeds):
            continue
        target = np.array([table["none", budgets[-1], s] for s in seeds])
        for variant in dict.fromkeys(r["variant"] for r in mine):
            cells = [[table.get((variant, b, s)) for b in budgets] for s in seeds]
            if any(v is None for row in cells for v in row):
                continue
            point, low, high = labels_to_reach(np.array(cells), budgets, target, reps=5_000)
            out.append(
                {"teacher": teacher, "variant": variant, "target_budget": budgets[-1],
                 "labels": point, "labels_low": low, "labels_high": high}
            )  # fmt: skip
    return out


#: the tables' columns: summary metric -> header
TABLE_METRICS = {
    "heldout_accuracy": "pref. acc.",
    "goal_accuracy": "goal pairs",
    "spearman_step": "Spearman step",
    "pearson_segment": "Pearson segment",
    "invariance_distractor": "inv. distractor",
}


def interval_cell(entry: dict, metric: str) -> str:
    """``IQM [low, high]`` of ``metric`` in an aggregate entry."""
    if math.isnan(entry[metric]):
        return "n/a"
    return f"{entry[metric]:.3f} [{entry[f'{metric}_low']:.3f}, {entry[f'{metric}_high']:.3f}]"


def write_tables(
    rows: list[dict], summary: list[dict], out_dir: Path, distractor_path: Path, domain: str
) -> None:
    """``out_dir/tables.md``, the study's tables in markdown (for docs/results.md): every
    teacher, variant and budget (IQM [95% interval]), each augmented variant against
    ``none`` seed by seed (same seed: same pairs, initial weights and member orders),
    labels to reach the baseline (``out_dir/labels_to_baseline.csv``), and the distractor
    test (``distractor_path``, if it ran) aggregated like the first table."""

    cell = interval_cell
    metrics = [m for m in TABLE_METRICS if not all(math.isnan(e[m]) for e in summary)]
    lines = [f"**{domain}: every cell** (IQM over seeds [95% stratified bootstrap interval])", ""]
    lines.append(
        "| teacher | variant | labels | seeds | "
        + " | ".join(TABLE_METRICS[m] for m in metrics)
        + " |"
    )
    lines.append("|---" * (4 + len(metrics)) + "|")
    for e in sorted(
        summary, key=lambda e: (e["teacher"], e["budget"], list(VARIANTS).index(e["variant"]))
    ):
        values = " | ".join(cell(e, m) for m in metrics)
        lines.append(
            f"| {e['teacher']} | {e['variant']} | {e['budget']} | {e['seeds']} | {values} |"
        )
    ranker_path = out_dir / NO_PIXEL_RANKER
    if not ranker_path.exists():
        ranker_path = distractor_path.parent / NO_PIXEL_RANKER  # from_results: beside them
    if ranker_path.exists():
        ranker = read_results(ranker_path)[0]
        values = " | ".join(
            f"{ranker[m]:.3f}" if isinstance(ranker.get(m), float) and not math.isnan(ranker[m])
            else "n/a"
            for m in metrics
        )  # fmt: skip
        lines.append(f"| any | no pixels: -sum a^2 | none | 1 | {values} |")
    accuracy = {
        (r["teacher"], r["variant"], r["budget"], r["seed"]): r["heldout_accuracy"] for r in rows
    }
    lines += [
        "",
        f"**{domain}: against `none`, seed by seed** (held-out preference accuracy: "
        "mean paired difference [smallest, largest], seeds where the variant is higher)",
        "",
    ]
    lines += ["| teacher | labels | variant | difference | higher in |", "|---|---|---|---|---|"]
    order = list(VARIANTS)
    groups = {(t, b, v) for t, v, b, _ in accuracy if v != "none"}
    for teacher, budget, variant in sorted(groups, key=lambda g: (g[0], g[1], order.index(g[2]))):
        diff = np.array([
            value - accuracy[teacher, "none", budget, seed]
            for (t, v, b, seed), value in accuracy.items()
            if (t, v, b) == (teacher, variant, budget) and (t, "none", b, seed) in accuracy
        ])  # fmt: skip
        if diff.size:
            lines.append(
                f"| {teacher} | {budget} | {variant} | {diff.mean():+.3f} "
                f"[{diff.min():+.3f}, {diff.max():+.3f}] | {int((diff > 0).sum())} of {diff.size} |"
            )
    reach_path = out_dir / "labels_to_baseline.csv"
    if reach_path.exists():
        lines += [
            "",
            f"**{domain}: labels to reach the baseline** (`none`'s held-out accuracy at "
            "its largest budget, per seed; inf: not within the budgets)",
            "",
        ]
        lines += [
            "| teacher | variant | target budget | labels [95% interval] |",
            "|---|---|---|---|",
        ]
        for r in read_results(reach_path):
            lines.append(
                f"| {r['teacher']} | {r['variant']} | {r['target_budget']:g} | "
                f"{r['labels']:g} [{r['labels_low']:g}, {r['labels_high']:g}] |"
            )
    if distractor_path.exists():
        lines += ["", *distractor_table(read_results(distractor_path), domain)]
    (out_dir / "tables.md").write_text("\n".join(lines) + "\n")


DISTRACTOR_VIEWS = [f"accuracy_{v}" for v in VIEWS] + ["drop"]


def distractor_group(r: dict) -> tuple:
    """``(cue, strength, budget, variant's index in VARIANTS, lambda_I)`` of a distractor
    run: the cell its table row and its bar average it into (issue 13's CSVs lack the first,
    second and last columns: colour, 100%, 0.6)."""
    mode = r.get("cue_mode") or "label"
    cue = r.get("cue", "colour") if mode == "label" else f"{r['cue']} ({mode})"
    return (
        cue, float(r.get("strength", 1.0)), int(r["budget"]),
        list(VARIANTS).index(r["variant"]), float(r.get("lambda_inv", 0.6)),
    )  # fmt: skip


def paired_table(cued: list[dict]) -> list[str]:
    """Per model (each seed its own row): accuracy on the paired views and the flip rate,
    so a reliance on the cue that changes sign from seed to seed stays visible."""
    rows = [r for r in cued if r.get("flip_rate") not in (None, "")]
    if not rows:
        return []
    lines = [
        "**Per model, on paired views** (one base texture behind both segments; only the cue "
        "changes: kept, absent, inverted; flip rate: the share of pairs whose predicted order "
        "the cue's swap changes)",
        "",
        "| cue | on pairs | labels | variant | lambda_I | seed | cue kept | cue absent "
        "| cue inverted | flip rate |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in sorted(rows, key=lambda r: (distractor_group(r), int(r["seed"]))):
        cue, strength, budget, variant, lam = distractor_group(r)
        values = " | ".join(f"{float(r[f'accuracy_{v}']):.2f}" for v in PAIRED_VIEWS)
        lines.append(
            f"| {cue} | {strength:.0%} | {budget} | {list(VARIANTS)[variant]} | {lam:g} | "
            f"{r['seed']} | {values} | {float(r['flip_rate']):.2f} |"
        )
    return lines


def distractor_table(cued: list[dict], domain: str) -> list[str]:
    """The distractor test's markdown table: one row per cue, strength, budget, variant and
    lambda_I (IQM over seeds [95% interval]), with the training rule under it."""
    lines = [
        f"**{domain}: the distractor test** (trained with the cue; held-out pairs clean, "
        "cue kept, cue absent, cue inverted; drop = absent - inverted; IQM over seeds "
        "[95% stratified bootstrap interval])",
        "",
        "| cue | on pairs | labels | variant | lambda_I | seeds | epochs | clean | cue kept "
        "| cue absent | cue inverted | drop |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]

    for group_key in sorted({distractor_group(r) for r in cued}):
        group = [r for r in cued if distractor_group(r) == group_key]
        cue, strength, budget, variant, lam = group_key
        entry = iqm_entries(group, DISTRACTOR_VIEWS)
        values = " | ".join(interval_cell(entry, v) for v in DISTRACTOR_VIEWS)
        epochs = sorted(int(r["epochs"]) for r in group)
        lines.append(
            f"| {cue} | {strength:.0%} | {budget} | {list(VARIANTS)[variant]} | "
            f"{lam:g} | {len(group)} | {epochs[0]}-{epochs[-1]} | {values} |"
        )
    rules = sorted({r.get("training_rule", "B-Pref's rule, at most 4 epochs") for r in cued})
    lines += ["", f"Training: {'; '.join(rules)}."]
    paired = paired_table(cued)
    return [*lines, "", *paired] if paired else lines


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
    teachers = sorted({s["teacher"] for s in summary})
    styles = dict(zip(teachers, ["-", "--", ":", "-."], strict=False))
    for ax, (metric, title) in zip(axes.flat, panels, strict=True):
        for i, variant in enumerate(VARIANTS):
            for teacher in teachers:
                group = [s for s in summary if (s["variant"], s["teacher"]) == (variant, teacher)]
                if not group:
                    continue
                x = [s["budget"] for s in group]
                y = np.array([s[metric] for s in group])
                low = np.nan_to_num(y - np.array([s[f"{metric}_low"] for s in group]))
                high = np.nan_to_num(np.array([s[f"{metric}_high"] for s in group]) - y)
                label = variant if len(teachers) == 1 else f"{variant}, {teacher}"
                ax.errorbar(
                    x, y, yerr=[low, high], marker="o", capsize=3, label=label,
                    color=f"C{i}", linestyle=styles[teacher],
                )  # fmt: skip
        ax.set_xscale("log")
        ax.set_xlabel("labels")
        ax.set_title(title, fontsize=10)
        ax.grid(alpha=0.3)
    axes.flat[0].legend(title="augmentation", fontsize=7)
    fig.suptitle(f"Reward recovery on {domain} (IQM and 95% bootstrap interval over seeds)")
    fig.tight_layout()
    fig.savefig(out_dir / "reward_recovery.png", dpi=110)
    plt.close(fig)


def plot_distractor(cued: list[dict], path: Path, domain: str) -> None:
    """Held-out accuracy clean and with the cue inverted, per variant and lambda_I: a row
    of panels per cue kind, a column per strength, each as wide as its arms (IQM and 95%
    interval over seeds; labels: every budget but the smallest is named)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    groups = {distractor_group(r) for r in cued}
    cues = sorted({g[0] for g in groups})
    strengths = sorted({g[1] for g in groups})
    smallest = min(g[2] for g in groups)
    widths = [max(3, len({g[2:] for g in groups if g[1] == s})) for s in strengths]
    fig, axes = plt.subplots(
        len(cues), len(strengths), squeeze=False, figsize=(2 + 0.45 * sum(widths), 4.2 * len(cues)),
        gridspec_kw={"width_ratios": widths},
    )  # fmt: skip
    for ax, (cue, strength) in zip(
        axes.flat, [(c, s) for c in cues for s in strengths], strict=True
    ):
        arms = sorted(g for g in groups if g[:2] == (cue, strength))
        if not arms:
            ax.set_visible(False)
            continue
        names = [list(VARIANTS)[g[3]] for g in arms]
        for j, (view, colour, legend) in enumerate(
            (("clean", "C0", "clean"), ("inverted", "C3", "cue inverted"))
        ):
            for i, key in enumerate(arms):
                entry = iqm_entries(
                    [r for r in cued if distractor_group(r) == key], [f"accuracy_{view}"]
                )
                y = entry[f"accuracy_{view}"]
                err = [[y - entry[f"accuracy_{view}_low"]], [entry[f"accuracy_{view}_high"] - y]]
                ax.bar(i + 0.4 * j - 0.2, y, 0.4, yerr=err, color=colour, capsize=2,
                       label=legend if i == 0 else None)  # fmt: skip
        ax.set_xticks(range(len(arms)))
        ax.set_xticklabels(
            [
                (name if name == "none" else f"{name} {lam:g}")
                + ("" if budget == smallest else f" ({budget} labels)")
                for (_, _, budget, _, lam), name in zip(arms, names, strict=True)
            ],
            rotation=70, fontsize=7,
        )  # fmt: skip
        ax.axhline(0.8, color="k", linestyle=":", linewidth=1)
        ax.set_ylim(0, 1)
        title = (
            f"{cue}: cue-free control" if strength == 0 else f"{cue} cue, {strength:.0%} of pairs"
        )
        ax.set_title(title, fontsize=9)
        ax.grid(axis="y", alpha=0.3)
    for row in axes:
        row[0].set_ylabel("held-out accuracy")
    axes[0][0].legend(fontsize=7)
    fig.suptitle(f"The distractor test on {domain} (dotted: the 0.8 goal, cue inverted)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


class StudyData(NamedTuple):
    """The episodes a study trains and scores on, split once by ``data_seed``."""

    train_store: TrajectoryStore  # the training episodes' steps: query pairs come from it
    heldout_store: TrajectoryStore  # the held-out episodes' steps: scored pairs
    heldout_episodes: list[TensorDict]  # the same episodes whole: per-step scores
    frame_shape: tuple[int, ...]
    action_dim: int  # 0: the reward reads no action (``use_action: false``)


def recovery(cfg: DictConfig, data: StudyData, heldout_pairs, results: Path) -> list[dict]:
    """Every (teacher, seed, budget, variant) cell not in ``results``; rows written as they end."""
    train_store, heldout = data.train_store, data.heldout_episodes
    frame_shape, action_dim = data.frame_shape, data.action_dim
    rows = read_results(results) if results.exists() else []
    done = {cell(row) for row in rows}
    if done:
        print(f"{len(done)} finished runs in {results}: kept, not redone")
    for teacher_name in cfg.teachers:
        for seed in seeds(cfg):
            runs = [(b, v) for b in cfg.budgets for v in cfg.variants]
            runs += [(cfg.ablation_budget, v) for v in cfg.ablations]
            runs = [r for r in runs if (teacher_name, r[1], r[0], seed) not in done]
            if not runs:
                continue
            generator = torch.Generator().manual_seed(1000 + seed)
            teacher = SimulatedTeacher.from_preset(teacher_name, seed=seed)
            largest = max([*cfg.budgets, cfg.ablation_budget if cfg.ablations else 0])
            pool = train_store.sample_pairs(largest, cfg.segment, generator)
            labels, answered = teacher.label(pool)
            pool["label"] = labels
            for budget, variant in runs:
                pairs = pool[:budget][answered[:budget]]
                tic = time.perf_counter()
                ensemble, epochs = train(cfg, variant, pairs, frame_shape, action_dim, seed)
                train_s = time.perf_counter() - tic
                metrics = score_reward(
                    cfg, ensemble, heldout_pairs, heldout, torch.Generator().manual_seed(seed)
                )
                row = {"domain": cfg.domain, "teacher": teacher_name, "variant": variant}
                row.update(budget=budget, seed=seed)
                rows.append({**row, **metrics, "epochs": epochs, "train_s": round(train_s, 1)})
                print(
                    f"{teacher_name} seed {seed} budget {budget:4d} {variant:6s}: "
                    f"acc {metrics['heldout_accuracy']:.3f} goal {metrics['goal_accuracy']:.3f} "
                    f"spearman {metrics['spearman_step']:.3f} "
                    f"inv noise {metrics['invariance_noise']:.3f} ({train_s:.0f} s)",
                    flush=True,
                )
                write_results(results, rows)  # every run, as soon as it ends
    return rows


def seeds(cfg: DictConfig) -> range:
    """The seeds a study runs: ``cfg.seeds`` of them from ``cfg.first_seed`` (tuning: 100+)."""
    return range(cfg.first_seed, cfg.first_seed + cfg.seeds)


def distractor_rule(cfg: DictConfig) -> dict:
    """The distractor test's training rule (``RewardTrainer``'s arguments)."""
    d = cfg.distractor
    return {"max_epochs": d.epochs, "stop_accuracy": d.stop_accuracy, "stop_on": d.stop_on}


def describe_rule(rule: dict) -> str:
    """The rule as the CSV's ``training_rule`` column says it."""
    if rule["stop_accuracy"] is None:
        return f"fixed {rule['max_epochs']} epochs"
    return (
        f"stop past {rule['stop_accuracy']} training accuracy on the "
        f"{rule['stop_on']} pairs, at most {rule['max_epochs']} epochs"
    )


def distractor_cell(row: dict) -> tuple:
    """What identifies one run of the distractor test."""
    return (
        row["cue"], float(row["strength"]), row["variant"], float(row["lambda_inv"]),
        int(row["budget"]), int(row["seed"]), row["training_rule"], str(row["use_action"]),
        row.get("reward", "env"), row.get("cue_mode") or "label",
    )  # fmt: skip


def distractor(cfg: DictConfig, data: StudyData, path: Path) -> list[dict]:
    """The distractor test (``torchrl_pref.studies.distractor``): a scenery cue that gives
    the label away on ``strength`` of the training pairs.

    Cues of two kinds (``distractor.cues``): ``colour``, warm vs cool smooth textures that
    a blur keeps, and ``pattern``, two phases of a 1-pixel checkerboard of equal means
    that a blur of the static pixels removes. The reward reads pixels only
    (``distractor.use_action: false``: an action would let it tell behaviours apart
    without looking), is trained by ``distractor.stop_on`` (``augmented``: until the
    augmented pairs are right too, so the augmentation has acted) and scored in float32
    on held-out pairs clean, with the cue kept, absent and inverted. ``drop = absent -
    inverted``: how much the model follows the scenery rather than the agent. Each
    augmented variant runs at every ``distractor.lambdas``.

    The same held-out pairs are also scored on paired views (one base texture behind both
    segments, only the cue changing: ``accuracy_paired_*``) and per model by
    ``flip_rate``, the share of pairs whose predicted order the cue's swap changes.
    ``distractor.cue_modes``: ``label`` (the cue follows the label) and the control
    ``decorrelated`` (the cue on the pairs, independent of their labels).
    """
    train_store, heldout_store, frame_shape = data.train_store, data.heldout_store, data.frame_shape
    d = cfg.distractor
    rule = distractor_rule(cfg)
    training_rule = describe_rule(rule)
    rows = read_results(path) if path.exists() else []
    done = {distractor_cell(row) for row in rows}
    pairs = heldout_store.sample_pairs(
        cfg.heldout_pairs, cfg.segment, torch.Generator().manual_seed(12345)
    )
    pairs = with_visible_reward(pairs, d.reward)
    truth, _ = SimulatedTeacher.from_preset("oracle").label(pairs)
    action_dim = pairs["segments", "action"].shape[-1] if d.use_action else 0

    def cell_of(cue, mode, strength, variant, lam, budget, seed) -> tuple:
        """``distractor_cell`` of the row this run would write."""
        row = {"cue": cue, "strength": strength, "variant": variant, "lambda_inv": lam}
        row.update(budget=budget, seed=seed, training_rule=training_rule, cue_mode=mode)
        return distractor_cell({**row, "use_action": bool(d.use_action), "reward": d.reward})

    runs = [
        (variant, lam)
        for variant in d.variants
        for lam in ([0.0] if variant == "none" else d.lambdas)
    ]
    families, views = {}, {}
    for cue in d.cues:  # the held-out views depend on the cue alone
        families[cue] = cue_families(cue, d.textures, frame_shape[-1])
        views[cue] = heldout_views(pairs, truth, families[cue], torch.Generator().manual_seed(777))
        paired = cue_families(cue, d.textures, frame_shape[-1], paired=True)
        views[cue].update(paired_views(pairs, truth, paired, torch.Generator().manual_seed(778)))
    grid = [
        (cue, mode, strength) for cue in d.cues for mode in d.cue_modes for strength in d.strengths
    ]
    for cue, mode, strength in grid:
        for seed in seeds(cfg):
            todo = [
                (b, v, lam)
                for b in d.budgets
                for v, lam in runs
                if cell_of(cue, mode, strength, v, lam, b, seed) not in done
            ]
            if not todo:
                continue
            pool = train_store.sample_pairs(
                max(d.budgets), cfg.segment, torch.Generator().manual_seed(2000 + seed)
            )
            pool = with_visible_reward(pool, d.reward)
            labels, answered = SimulatedTeacher.from_preset("oracle", seed=seed).label(pool)
            pool["label"] = labels
            generator = torch.Generator().manual_seed(seed)
            pool = cued_pairs(pool, families[cue], strength, generator, mode)
            for budget, variant, lam in todo:
                tic = time.perf_counter()
                chosen = pool[:budget][answered[:budget]]
                ensemble, epochs = train(
                    cfg, variant, chosen, frame_shape, action_dim, seed, lam, rule
                )
                accuracy = {
                    f"accuracy_{name}": reward_scores(ensemble, views[cue][name])["accuracy"]
                    for name in VIEWS
                }
                # the paired views' returns once: their accuracy and the flip rate read them
                returns = {
                    name: segment_returns(ensemble, views[cue][name]) for name in PAIRED_VIEWS
                }
                for name in PAIRED_VIEWS:
                    scores = pair_scores(returns[name], *true_returns(views[cue][name]))
                    accuracy[f"accuracy_{name}"] = scores["accuracy"]
                flips = flip_rate(returns["paired_kept"], returns["paired_inverted"])
                row = {"domain": cfg.domain, "teacher": "oracle", "cue": cue, "cue_mode": mode}
                row.update(strength=float(strength), variant=variant, lambda_inv=float(lam))
                row.update(budget=budget, seed=seed, **accuracy)
                row["drop"] = accuracy["accuracy_neutral"] - accuracy["accuracy_inverted"]
                row["flip_rate"] = flips
                row.update(epochs=epochs, training_rule=training_rule)
                row.update(use_action=bool(d.use_action), reward=d.reward, scores="float32")
                row["train_s"] = round(time.perf_counter() - tic, 1)
                rows.append(row)
                print(
                    f"distractor {cue} ({mode}) x{strength:g} seed {seed} budget {budget} "
                    f"{variant} lambda {lam:g}: "
                    + " ".join(
                        f"{k.removeprefix('accuracy_')} {v:.3f}" for k, v in accuracy.items()
                    )
                    + f" flip rate {flips:.3f} ({epochs} epochs, {row['train_s']:.0f} s)",
                    flush=True,
                )
                write_results(path, rows)
    return rows


def plot_returns(infos: list[dict], path: Path, domain: str) -> None:
    """A histogram of the episodes' true returns, stacked by behaviour."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(dict.fromkeys(info["behaviour"] for info in infos))
    values = [[i["return"] for i in infos if i["behaviour"] == name] for name in names]
    fig, ax = plt.subplots(figsize=(7, 3.5))
    ax.hist(values, bins=30, stacked=True, label=names)
    ax.set_xlabel("true episode return")
    ax.set_ylabel("episodes")
    ax.set_title(f"{domain}: {len(infos)} behaviour episodes", fontsize=10)
    ax.legend(fontsize=7, ncol=2)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


TEXT_COLUMNS = ("domain", "teacher", "variant", "cue_mode")


def read_results(path: Path) -> list[dict]:
    """The rows of a results.csv; files written before the teacher column are the oracle's."""
    rows = read_csv(path, text_columns=TEXT_COLUMNS)
    for row in rows:
        row.setdefault("teacher", "oracle")
    return rows


write_results = write_csv


#: The held-out scores of the ranker that reads no pixel (``studies.baselines``).
NO_PIXEL_RANKER = "no_pixel_ranker.csv"

#: What a study writes per cell, in its out_dir.
RESULT_FILES = ("results.csv", "distractor.csv")

#: Config keys that choose which cells run (not what a cell computes): they may change
#: between runs over the same results.
CELL_KEYS = {
    "seeds", "first_seed", "budgets", "variants", "teachers", "ablations", "distractor",
    "from_results", "from_distractor",
    "collect_only", "threads",
}  # fmt: skip


def check_same_setting(cfg: DictConfig, out_dir: Path) -> None:
    """Finished cells are kept only if they were computed with this setting: else refuse."""
    previous = out_dir / "config.yaml"
    if not previous.exists() or not any((out_dir / n).exists() for n in RESULT_FILES):
        return
    old = OmegaConf.to_container(OmegaConf.load(previous))
    new = OmegaConf.to_container(cfg, resolve=True)
    differ = sorted(
        k for k in set(old) | set(new) if k not in CELL_KEYS and old.get(k) != new.get(k)
    )
    if differ:
        changes = ", ".join(f"{k}: {old.get(k)!r} -> {new.get(k)!r}" for k in differ)
        raise ValueError(
            f"{out_dir} holds results computed with another setting ({changes}); "
            "choose another out_dir, or delete its results to recompute them."
        )


def cell(row: dict) -> tuple:
    """What identifies one run of the study: teacher, variant, budget, seed."""
    return row["teacher"], row["variant"], int(row["budget"]), int(row["seed"])


@hydra.main(config_path="config", config_name="reward_recovery", version_base="1.3")
def main(cfg: DictConfig) -> None:
    out_dir = Path(hydra.utils.to_absolute_path(cfg.out_dir))
    out_dir.mkdir(parents=True, exist_ok=True)
    if cfg.from_results:  # the summary and plot again from a results.csv, nothing trained
        rows = read_results(Path(hydra.utils.to_absolute_path(cfg.from_results)))
        summary = summarise(rows, out_dir)
        plot(summary, out_dir, rows[0]["domain"])
        results = Path(hydra.utils.to_absolute_path(cfg.from_results))
        distractor_path = results.parent / "distractor.csv"
        if cfg.from_distractor:
            distractor_path = Path(hydra.utils.to_absolute_path(cfg.from_distractor))
        write_tables(rows, summary, out_dir, distractor_path, rows[0]["domain"])
        print(f"wrote {out_dir / 'summary.csv'}, tables.md and {out_dir / 'reward_recovery.png'}")
        return
    if cfg.threads:
        torch.set_num_threads(cfg.threads)  # studies of two domains side by side: 1 each
    check_same_setting(cfg, out_dir)
    (out_dir / "config.yaml").write_text(OmegaConf.to_yaml(cfg, resolve=True))
    seed_everything(cfg.data_seed)
    start = time.perf_counter()
    cache = collect(cfg)
    episodes = cache.episodes()[: cfg.episodes]
    plot_returns(cache.infos[: cfg.episodes], out_dir / "returns.png", cfg.domain)
    if cfg.collect_only:
        print(f"{len(cache)} episodes in {cache.directory}; collect_only: nothing trained")
        return
    split = torch.randperm(len(episodes), generator=torch.Generator().manual_seed(cfg.data_seed))
    n_heldout = max(1, int(len(episodes) * cfg.heldout_fraction))
    heldout = [episodes[i] for i in split[:n_heldout].tolist()]
    train_store = make_store([episodes[i] for i in split[n_heldout:].tolist()])
    heldout_store = make_store(heldout)
    frame_shape = tuple(episodes[0]["pixels"].shape[-3:])
    action_dim = episodes[0]["action"].shape[-1] if cfg.use_action else 0
    returns = [info["return"] for info in cache.infos[: cfg.episodes]]
    print(
        f"{len(episodes)} episodes ({sum(e.numel() for e in episodes)} frames), returns "
        f"{min(returns):.1f} .. {max(returns):.1f}; {n_heldout} held out"
    )
    heldout_pairs = heldout_store.sample_pairs(
        cfg.heldout_pairs, cfg.segment, torch.Generator().manual_seed(12345)
    )
    # what a reward must beat: the held-out pairs ranked by the actions alone (no pixel)
    ranker = action_cost_scores(heldout_pairs)
    ranker["heldout_accuracy"] = ranker.pop("accuracy")  # the results' name
    write_results(out_dir / NO_PIXEL_RANKER, [ranker])
    data = StudyData(train_store, heldout_store, heldout, frame_shape, action_dim)
    results = out_dir / "results.csv"
    rows = recovery(cfg, data, heldout_pairs, results)
    if cfg.distractor.budgets:
        distractor(cfg, data, out_dir / "distractor.csv")
    if not rows:  # budgets: []: the distractor test alone
        cued = read_results(out_dir / "distractor.csv")
        (out_dir / "tables.md").write_text("\n".join(distractor_table(cued, cfg.domain)) + "\n")
        plot_distractor(cued, out_dir / "distractor.png", cfg.domain)
        print(f"done in {time.perf_counter() - start:.0f} s: {out_dir / 'distractor.csv'}")
        return
    summary = summarise(rows, out_dir)
    plot(summary, out_dir, cfg.domain)
    write_tables(rows, summary, out_dir, out_dir / "distractor.csv", cfg.domain)
    print(f"done in {time.perf_counter() - start:.0f} s: {results}, {out_dir / 'summary.csv'}")


if __name__ == "__main__":
    main()
