"""Smoke tests of recipes/pebble_aug.py: every domain, tiny settings, as a user runs it."""

from __future__ import annotations

import csv
import json
import logging
import math
import os
import re
import shutil
import struct
import subprocess
import sys
from pathlib import Path

import pytest
import torch
import yaml

from torchrl_pref import PreferenceBuffer
from torchrl_pref.data.steps import segment_steps, transitions
from torchrl_pref.envs import DOMAINS

REPO = Path(__file__).resolve().parents[2]
TINY = [
    "collector.total_frames=400",
    "collector.frames_per_batch=100",
    "collector.init_random_frames=100",
    "env.max_steps=100",  # four episodes: a held-out one and queries' (and short evaluations)
    "pebble.unsupervised_frames=100",
    "pebble.segment=10",
    "pebble.feedback_per_round=8",
    "pebble.max_feedback=16",
    "pebble.num_interact=100",
    "pebble.large_batch=2",
    "reward.epochs=1",
    "reward.batch_pairs=8",
    "eval.interval=100000",
    "eval.episodes=1",
    "eval.final_episodes=1",
    "eval.video=false",  # one more episode, rendered: on in the tests of videos
    "replay_buffer.batch_size=64",
    "optim.utd_ratio=0.1",
]


def run_recipe(tmp_path: Path, *overrides: str) -> Path:
    run_dir = tmp_path / "run"
    cmd = [sys.executable, str(REPO / "recipes" / "pebble_aug.py"), *TINY, *overrides]
    cmd += [f"run_dir={run_dir}", f"hydra.run.dir={tmp_path / 'hydra'}"]
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=600, cwd=tmp_path)
    assert done.returncode == 0, done.stderr[-3000:]
    return run_dir


def test_the_constant_reward_control_trains_sac_on_the_constant_alone(tmp_path):
    """``reward.learned=false reward.constant=-1``: every SAC transition's reward is -1 (the
    true reward kept beside it, not used), no label asked, and the summary says so."""
    sys.path.insert(0, str(REPO / "recipes"))
    from omegaconf import OmegaConf
    from utils import make_replay_buffer, make_trajectory_store

    from torchrl_pref.checkpoints import RunCheckpoints

    run_dir = run_recipe(
        tmp_path, "reward.learned=false", "reward.constant=-1.0", "checkpoint.interval=100"
    )
    cfg = OmegaConf.load(run_dir / "config.yaml")
    rb, store = make_replay_buffer(cfg), make_trajectory_store(cfg)
    RunCheckpoints(run_dir, capacity=cfg.replay_buffer.size).load(rb, store)
    steps = rb.storage.get(slice(0, len(rb)))
    assert len(rb) == 400
    assert (steps["next", "reward"] == -1.0).all()
    assert steps["true_reward"].unique().numel() > 1  # MountainCar's fuel cost, unused
    summary = yaml.safe_load((run_dir / "summary.yaml").read_text())
    assert summary["labels"] == 0 and summary["asked"] == 0
    log = (tmp_path / "hydra" / "pebble_aug.log").read_text()
    assert "trained on a constant reward of -1.0 a step (no reward model)" in log


def read_scalar(run_dir: Path, name: str) -> list[float]:
    path = run_dir / "logs" / "pebble_aug" / "scalars" / f"{name}.csv"
    with open(path) as f:
        return [float(row[1]) for row in csv.reader(f)]


@pytest.mark.parametrize("domain", DOMAINS)
def test_recipe_runs_each_domain(tmp_path, domain):
    video = domain == "mountaincar"
    run_dir = run_recipe(tmp_path, f"env.domain={domain}", f"eval.video={str(video).lower()}")
    summary = yaml.safe_load((run_dir / "summary.yaml").read_text())
    assert summary["frames"] == 400
    assert summary["asked"] == 16 and summary["labels"] == 16  # two rounds of 8 (oracle)
    # the recipe logs through `logging`: its lines reach Hydra's log file too
    assert "summary: {'frames': 400" in (tmp_path / "hydra" / "pebble_aug.log").read_text()
    assert 0 < summary["reward_train_s"] <= summary["feedback_s"] < summary["wall_s"]
    assert len(PreferenceBuffer(run_dir / "preferences")) == 16  # labels persisted
    for name in (
        "eval/return_after_pretraining",
        "reward/loss_ce",
        "reward/loss_inv",
        "reward/accuracy",
        "reward/epochs",
        "reward/heldout_accuracy",
        "feedback/asked",
        "train/loss_qvalue",
        "time/relabel",
    ):
        values = read_scalar(run_dir, name)
        assert values and all(math.isfinite(v) for v in values), name
    if domain == "sweep_into":
        assert read_scalar(run_dir, "eval/success_after_pretraining")
    if video:  # the final episode, rendered: an mp4, and TorchRL's log_video (CSV: a tensor)
        (mp4,) = (run_dir / "videos").glob("eval_frame400.mp4")
        assert mp4.stat().st_size > 1000
        (logged,) = (run_dir / "logs" / "pebble_aug" / "videos" / "eval").glob("video_400.pt")
        clip = torch.load(logged)
        assert clip.dtype == torch.uint8 and clip.shape[0] == 1 and clip.shape[2:] == (3, 84, 84)
        assert 2 <= clip.shape[1] <= 1000 and clip.float().std() > 0
    # what the run leaves on disk follows its 400 frames, not the stores' 100k slots
    # (measured before: a 2.0 GB checkpoint, the trajectory store dumped at capacity)
    frames = disk_bytes(run_dir / "stores" / "trajectories")
    assert 400 * 3 * 84 * 84 <= frames <= 1.1 * 400 * 3 * 84 * 84
    assert disk_bytes(run_dir) < 300e6, disk_bytes(run_dir)


def disk_bytes(path: Path) -> int:
    """Bytes the files under ``path`` take on disk (a sparse file counts what it holds)."""
    return sum(f.stat().st_blocks * 512 for f in path.rglob("*") if f.is_file())


def test_pebble_from_states_runs_with_the_state_reward_model(tmp_path):
    """B-Pref's PEBBLE: the reward's MLP members read the state (``reward.input=state``)."""
    run_dir = run_recipe(tmp_path, "reward.input=state", "reward.augment=false")
    summary = yaml.safe_load((run_dir / "summary.yaml").read_text())
    assert summary["labels"] == 16 and summary["final_eval_return"] is not None
    from torchrl_pref import RewardEnsemble

    reward = RewardEnsemble.load(run_dir / "reward_model")
    assert reward.config()["frame_shape"] == [2] and reward.input_key == "observation"
    assert read_scalar(run_dir, "reward/loss_ce") and not any(
        read_scalar(run_dir, "reward/loss_inv")
    )


def test_baseline_through_the_same_path(tmp_path):
    run_dir = run_recipe(tmp_path, "reward.augment=false")
    assert read_scalar(run_dir, "reward/loss_inv") == [0.0, 0.0]
    assert not (
        run_dir / "logs" / "pebble_aug" / "scalars" / "reward" / "accuracy_aug.csv"
    ).exists()


def tiny_cfg(**changes):
    from omegaconf import OmegaConf

    cfg = OmegaConf.load(REPO / "recipes" / "config" / "pebble_aug.yaml")
    cfg.teacher = OmegaConf.load(REPO / "recipes" / "config" / "teacher" / "simulated.yaml")
    for key, value in changes.items():
        OmegaConf.update(cfg, key, value)
    return cfg


@pytest.mark.parametrize(
    "key, value, match",
    [
        ("pebble.segment", 0, r"pebble\.segment must be an integer >= 1"),
        ("reward.epochs", 0, r"reward\.epochs"),
        ("pebble.feedback_per_round", 0, r"pebble\.feedback_per_round"),
        ("reward.batch_pairs", 0, r"reward\.batch_pairs"),
        ("eval.episodes", 0, r"eval\.episodes"),
        ("collector.frames_per_batch", 0, r"collector\.frames_per_batch"),
        ("pebble.max_feedback", -1, r"pebble\.max_feedback"),
        ("collector.total_frames", 10, r"collector\.total_frames=10 is less than one batch"),
        ("pebble.segment", 5000, r"pebble\.segment=5000 is longer than an episode"),
        ("replay_buffer.size", 20, r"replay_buffer\.size=20 must hold at least one segment"),
        ("reward.lr", 0.0, r"reward\.lr"),
        (
            "env.max_steps",
            0,
            r"env\.max_steps must be null \(the domain's limit\) or an integer >= 1",
        ),
        ("env.max_steps", 5, r"pebble\.segment=50 is longer than an episode of mountaincar \(5 "),
        ("policy.activation", "gelu", r"policy\.activation must be one of \['relu', 'tanh'\]"),
        ("env.domain", "pong", r"env\.domain"),
        ("reward.frame", "during", r"reward\.frame"),
        ("reward.heldout_every", 1, r"reward\.heldout_every must be 0"),
        ("collector.num_workers", 0, r"collector\.num_workers"),
        ("collector.backend", "spark", r"collector\.backend must be one of \['local', 'ray'\]"),
        ("reward.input", "state", r"reward\.augment=true augments frames"),
        (
            "reward.constant",
            -1.0,
            r"reward\.constant=-1\.0 replaces the reward .* set reward\.learned=false",
        ),
        ("teacher.bogus", 1, r"teacher\.bogus is not a key of teacher=simulated"),
        (
            "collector.num_workers",
            3,
            r"frames_per_batch=250 must be a multiple of collector\.num_workers=3",
        ),
    ],
)
def test_bad_config_values_are_refused_naming_the_key(key, value, match):
    schema = recipe_module("schema")
    cfg = tiny_cfg(**{key: value})
    with pytest.raises(ValueError, match=match):
        schema.validate_config(cfg)


def human_cfg(**changes):
    """``tiny_cfg`` with ``teacher=human``."""
    from omegaconf import OmegaConf

    cfg = tiny_cfg()
    cfg.teacher = OmegaConf.load(REPO / "recipes" / "config" / "teacher" / "human.yaml")
    for key, value in changes.items():
        OmegaConf.update(cfg, key, value)
    return cfg


def schema_rules():
    """Every key the schema holds -> (its type, its rule, a config of its teacher kind)."""
    import importlib

    sys.path.insert(0, str(REPO / "recipes"))  # recipe_module's (defined below; collection)
    schema = importlib.import_module("schema")
    keys = {k: (*v, tiny_cfg) for k, v in schema.schema_keys().items()}
    for kind, make in (("simulated", tiny_cfg), ("human", human_cfg)):
        for key, (hint, rule) in schema.schema_keys(schema.TEACHERS[kind], "teacher.").items():
            keys[f"{key}@{kind}" if key == "teacher.kind" else key] = (hint, rule, make)
    return keys


def bad_values(hint, rule) -> list:
    """Values ``rule`` refuses for a key of type ``hint``: past each bound, NaN and the
    infinities, the wrong types, texts outside the choices or the lengths, bad items."""
    schema = recipe_module("schema")
    base, nullable = schema._unwrap(hint)
    origin = getattr(base, "__origin__", None)
    bad = [] if nullable else [None]
    if base is bool:
        return [*bad, 1, 0, "true", [True]]
    if base in (int, float):
        bad += ["1", [1], True, math.nan, math.inf, -math.inf]
        step = 1 if base is int else max(1e-6, abs(rule.high) * 1e-9)
        bad += [rule.low if rule.open_low else rule.low - step, rule.high + step]
        return bad + ([1.5, float(rule.low + 1)] if base is int else [])
    if base is str:
        bad += [3, True, ["x"]]
        if rule.choices is not None:
            return [*bad, "bogus", "", rule.choices[0].upper() + "x"]
        low, high = rule.length
        return [*bad, "x" * (high + 1), *([""] if low >= 1 else [])]
    if origin is list:
        (item,) = base.__args__
        good = rule.items.low + (1 if rule.items.open_low else 0)
        low, high = rule.length
        bad += ["x", [good] * (high + 1), [good, "x"], [good, rule.items.high * 2]]
        bad += [[good, math.nan]] if item is float else [[good, 1.5]]
        return bad + ([[]] if low >= 1 else [])
    if origin is dict:
        return [*bad, "x", [1], {"num_cpus": -1}, {"num_cpus": math.nan}, {"a": {"b": -2}}]
    raise AssertionError(f"no bad values for {hint}")


def test_every_schema_field_has_a_rule():
    """One home per key: every field of the schema (and of each teacher's) carries its
    bounds, choices or lengths, and says what null means where null is allowed."""
    schema = recipe_module("schema")
    assert schema.missing_rules() == []
    for kind, teacher in schema.TEACHERS.items():
        assert schema.missing_rules(teacher, "teacher.") == [], kind
    # every key of the YAML is a field (Hydra checks pebble_aug.yaml; the teachers' here)
    from omegaconf import OmegaConf

    for kind, teacher in schema.TEACHERS.items():
        yaml_keys = set(OmegaConf.load(REPO / "recipes" / "config" / "teacher" / f"{kind}.yaml"))
        assert yaml_keys == {f.name for f in schema.fields(teacher)}, kind
    assert set(schema.CHOICES["teacher.kind"]) == {"simulated", "human"}


@pytest.fixture
def roomy_machine(monkeypatch):
    """Memory and disk left unchecked (their rule has its own test): tests of other rules
    pass on any machine."""
    schema = recipe_module("schema")
    monkeypatch.setattr(schema, "available_memory", lambda: (None, None))
    monkeypatch.setattr(schema, "free_disk", lambda path: (path, 10**15))


@pytest.mark.parametrize("key", sorted(schema_rules()))
def test_every_key_refuses_what_its_rule_refuses_naming_the_key(key, roomy_machine):
    """Each key, each side of its rule (replaces the lists of keys by rule kept here)."""
    schema = recipe_module("schema")
    hint, rule, make = schema_rules()[key]
    name = key.split("@")[0]
    from omegaconf import OmegaConf

    schema.validate_config(make())  # the tiny config itself passes
    for value in bad_values(hint, rule):
        cfg = make()
        OmegaConf.update(cfg, name, value, merge=False)  # replaced, never merged into
        with pytest.raises(ValueError, match=rf"^{re.escape(name)} must be "):
            schema.validate_config(cfg)


@pytest.mark.parametrize(
    "key", ["collector.total_frames", "pebble.segment", "optim.lr", "reward.lambda_inv",
            "reward.stop_accuracy", "teacher.equal_threshold", "reward.sigmas"],
)  # fmt: skip
def test_random_bad_values_are_refused_naming_the_key(key, roomy_machine):
    from hypothesis import given, settings
    from hypothesis import strategies as st

    schema = recipe_module("schema")
    hint, rule, make = schema_rules()[key]

    @settings(max_examples=25, deadline=None)
    @given(st.one_of(st.floats(), st.integers(), st.text(max_size=4), st.booleans()))
    def checked(value):
        base, _ = schema._unwrap(hint)
        try:
            schema.check_key(key, value, hint, rule)
        except ValueError as err:
            assert str(err).startswith(f"{key} must be ")
            with pytest.raises(ValueError, match=rf"^{re.escape(key)} must be "):
                schema.validate_config(make(**{key: value}))
        else:  # accepted: of its type, finite, within its bounds
            assert isinstance(value, int | float) and not isinstance(value, bool)
            assert base is float or isinstance(value, int)
            assert math.isfinite(value) and rule.low <= value <= rule.high

    checked()


def _choices(key):
    return recipe_module("schema").CHOICES[key]


#: Overrides that had no bound (issue 38): they failed late after making the run dir
#: (numpy's seed, the reward CNN, the device, the port, an allocation), hung (utd_ratio,
#: episodes, the teacher's wait) or ran as something else (run_dir='' in the working
#: directory, a stop accuracy never reached, resume='' a fresh start).
UNBOUNDED = [
    "run_dir=''", "resume=''", "seed=-1", "arm_name=''", "device=bogus", "device=cuda:7",
    "threads=100000", "env.size=10", "env.size=1000000", "env.frame_stack=0",
    "env.max_steps=1000000000", "replay_buffer.size=1000000000000",
    "replay_buffer.size=100000000", "replay_buffer.batch_size=1000000000",
    "collector.total_frames=100000000,collector.frames_per_batch=10000000",
    "collector.frames_per_batch=400,collector.num_workers=400",
    "collector.random_action_repeat=1000000000", "policy.hidden=[]",
    "policy.hidden=[100000000]", "policy.feature_dim=0", "optim.utd_ratio=1e12",
    "optim.utd_ratio=nan", "optim.utd_ratio=0", "optim.alpha_init=1e300",
    "pebble.large_batch=1000000", "pebble.knn_k=100000", "pebble.max_feedback=10000000",
    "reward.members=1000000", "reward.stop_accuracy=2.0", "reward.batch_pairs=100000000",
    "reward.heldout_pairs=1000000000", "reward.sigmas=[1e9]", "reward.lambda_inv=1e300",
    "eval.final_episodes=1000000000", "eval.episodes=1000000000", "logger.query_videos=-1",
    "logger.exp_name=''", "logger.exp_name=../elsewhere", "logger.project=''",
    "teacher=human,teacher.port=70000", "teacher=human,teacher.timeout_s=inf",
    "teacher=human,teacher.answers_per_query=0", "teacher=human,teacher.host=''",
]  # fmt: skip


@pytest.mark.parametrize("override", UNBOUNDED)
def test_unbounded_overrides_are_refused_before_the_run_dir_exists(tmp_path, override, monkeypatch):
    """The recipe's own ``train`` (in this process: ``train_in_process``), each override
    refused naming its key before anything is built or written."""
    *before, override = override.split(",")
    key = override.split("=")[0]
    run_dir = tmp_path / "run"
    run_dir_override = [] if key == "run_dir" else [f"run_dir={run_dir}"]
    cwd = tmp_path / "cwd"
    cwd.mkdir()
    monkeypatch.chdir(cwd)  # run_dir='' would write here
    with pytest.raises(ValueError, match=rf"{re.escape(key)}(=\S+)? (must|needs|fills)"):
        train_in_process(*before, *run_dir_override, override)
    assert not run_dir.exists() and list(cwd.iterdir()) == []


def test_sizes_beyond_this_machine_s_memory_or_disk_are_refused_naming_the_key(monkeypatch):
    """Each buffer's bytes against the memory (all at once: RAM + swap; what the run fills:
    what is available now) and the labels' against the disk; measured before: sizes of
    10**6 to 10**12 failed at allocation, after the run directory was made."""
    schema = recipe_module("schema")
    # pebble_aug.yaml's defaults fill ~4.9 GB: 0.65 of frames in the replay buffer, 2.1 of
    # candidate pairs (100 queries x large_batch 10), 2.2 of a training batch as float32
    gb = 10**9
    monkeypatch.setattr(schema, "available_memory", lambda: (6 * gb, 12 * gb))
    monkeypatch.setattr(schema, "free_disk", lambda path: (path, 10**15))
    schema.validate_config(tiny_cfg())  # the defaults fit
    cases = [
        ({"replay_buffer.size": 10**6}, r"replay_buffer\.size=1000000 needs 21\.7 GB .* at once"),
        ({"env.size": 512}, r"replay_buffer\.size=100000 needs 78\.7 GB .*env\.size=512"),
        ({"collector.total_frames": 10**5, "collector.frames_per_batch": 10**5},
         r"collector\.frames_per_batch=100000 fills 4\.3 GB"),
        ({"collector.total_frames": 10**6, "replay_buffer.size": 200000},
         r"replay_buffer\.size=200000 fills 4\.3 GB"),
        ({"pebble.large_batch": 30}, r"pebble\.large_batch=30 fills 6\.4 GB"),
        ({"reward.batch_pairs": 1000}, r"reward\.batch_pairs=1000 needs 16\.9 GB"),
    ]  # fmt: skip
    for changes, match in cases:
        with pytest.raises(ValueError, match=match):
            schema.validate_config(tiny_cfg(**changes))
    monkeypatch.setattr(schema, "free_disk", lambda path: (path, 10**6))
    with pytest.raises(ValueError, match=r"pebble\.max_feedback=1000: the 400 labelled pairs"):
        schema.validate_config(tiny_cfg())
    schema.validate_config(tiny_cfg(**{"reward.learned": False}))  # asks for no label


@pytest.mark.parametrize(
    "preset, overrides",
    [("pebble_aug", []), ("pebble_aug", ["teacher=human"]), ("demo", []),
     ("demo", ["teacher=human"]), ("demo_study", ["arm=pebble"]),
     ("demo_study", ["arm=constant_cost"]), ("demo_study", ["arm=aug_moving_all_ties"]),
     ("mountaincar", []),
     ("quadruped_walk", []), ("sweep_into", [])],
)  # fmt: skip
def test_every_preset_follows_the_rules(preset, overrides, monkeypatch):
    """The shipped configs pass every rule (the sizes checked against a machine big enough
    for the GPU-scale ones)."""
    from hydra import compose, initialize_config_dir

    schema = recipe_module("schema")
    monkeypatch.setattr(schema, "available_memory", lambda: (None, None))
    monkeypatch.setattr(schema, "free_disk", lambda path: (path, 10**15))
    with initialize_config_dir(str(REPO / "recipes" / "config"), version_base="1.3"):
        cfg = compose(config_name=preset, overrides=overrides)
    schema.validate_config(cfg)


@pytest.mark.parametrize(
    "override",
    ["reward.lambda_inv=nan", "reward.lambda_inv=abc", "pebble.selector=bogus",
     "teacher.preset=bogus", "reward.sigmas=[-1.0]", "reward.region=left",
     "pebble.segment=1.5", "reward.bogus=1"],
)  # fmt: skip
def test_bad_overrides_are_refused_before_the_run_dir_exists(tmp_path, override):
    """Measured before: these made the run dir (and preferences/meta.json) or ran with NaNs.
    Types and unknown keys fail as Hydra composes (the schema), the rest in validate_config."""
    run_dir = tmp_path / "run"
    result = subprocess.run(  # Hydra's own files where they go (run_dir/hydra): removed
        [sys.executable, str(REPO / "recipes" / "pebble_aug.py"), f"run_dir={run_dir}", override],
        capture_output=True, text=True, cwd=tmp_path, timeout=300,
    )  # fmt: skip
    assert result.returncode != 0
    key = override.split("=")[0]
    assert key in result.stderr + result.stdout
    assert not run_dir.exists()


def test_a_resume_after_labels_outlived_their_checkpoint_asks_for_none_again(tmp_path):
    """Killed between round 2's commit and the next checkpoint: the resume starts from the
    checkpoint of round 1, the buffer already holds round 2's labels. Measured before: the
    round was asked again (24 appends into a 16-label buffer, 8 committed labels evicted)."""
    run_dir = run_recipe(tmp_path, "collector.total_frames=300", "checkpoint.interval=200")
    before = PreferenceBuffer(run_dir / "preferences")
    labels, observations = before.entry("label"), before.entry(("segments", "observation"))
    assert before.state()["end"] == 16  # both rounds committed
    # the kill: the checkpoint written after round 2 never happened
    shutil.rmtree(run_dir / "checkpoint")
    (run_dir / "checkpoint.old").rename(run_dir / "checkpoint")
    (run_dir / "summary.yaml").unlink()
    run_recipe(tmp_path, f"resume={run_dir}", "collector.total_frames=400")
    after = PreferenceBuffer(run_dir / "preferences")
    assert after.state()["end"] == 16  # no query asked again
    assert torch.equal(after.entry("label"), labels)  # no committed label evicted
    assert torch.equal(after.entry(("segments", "observation")), observations)
    summary = yaml.safe_load((run_dir / "summary.yaml").read_text())
    assert summary["asked"] == summary["labels"] == 16 and summary["frames"] == 400


def test_a_kill_after_the_final_checkpoint_is_finished_by_a_resume(tmp_path):
    """Killed after the run's last checkpoint, before the reward model and the summary were
    written. Measured before: resume= said "nothing to do", and neither was ever written."""
    run_dir = run_recipe(tmp_path, "collector.total_frames=300", "checkpoint.interval=100")
    summary = yaml.safe_load((run_dir / "summary.yaml").read_text())
    evaluations = (run_dir / "evaluations.csv").read_text()
    # the kill: the final checkpoint was written, nothing after it
    shutil.rmtree(run_dir / "reward_model")
    (run_dir / "summary.yaml").unlink()
    run_recipe(tmp_path, f"resume={run_dir}", "collector.total_frames=300")
    again = yaml.safe_load((run_dir / "summary.yaml").read_text())
    assert (run_dir / "reward_model" / "config.json").exists()
    for key in ("frames", "final_eval_return", "asked", "labels", "equal_labels"):
        assert again[key] == summary[key], key
    assert (run_dir / "evaluations.csv").read_text() == evaluations  # evaluated once
    # killed before the final evaluation: its checkpoint is the last batch's
    shutil.rmtree(run_dir / "checkpoint")
    (run_dir / "checkpoint.old").rename(run_dir / "checkpoint")
    shutil.rmtree(run_dir / "reward_model")
    (run_dir / "summary.yaml").unlink()
    run_recipe(tmp_path, f"resume={run_dir}", "collector.total_frames=300")
    again = yaml.safe_load((run_dir / "summary.yaml").read_text())
    assert again["final_eval_return"] is not None and again["frames"] == 300
    assert (run_dir / "reward_model" / "config.json").exists()


def test_resume_of_a_directory_without_a_run_writes_nothing(tmp_path):
    empty = tmp_path / "not_a_run"
    empty.mkdir()
    cmd = [sys.executable, str(REPO / "recipes" / "pebble_aug.py"), *TINY, f"resume={empty}"]
    cmd += [f"hydra.run.dir={tmp_path / 'h'}"]
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=300, cwd=tmp_path)
    assert done.returncode != 0 and "no checkpoint to resume from" in done.stderr
    assert list(empty.iterdir()) == []


def test_an_episode_goes_on_across_the_switch_to_the_policy():
    """One collector for the whole run: the seed steps end inside an episode, the policy
    finishes it, and its return counts every step (the teacher's thresholds)."""
    import torch
    from torchrl.envs import StepCounter

    utils = recipe_module("utils")
    cfg = tiny_cfg(**{"collector.frames_per_batch": 50, "collector.random_action_repeat": 10})
    env = utils.make_environment(cfg).append_transform(StepCounter(max_steps=80))
    policy, *_ = utils.make_sac_agent(cfg, env)
    collector = utils.make_collector(cfg, env, policy, total_frames=150, random_frames=50)
    data = torch.cat([batch.reshape(-1).exclude("loc", "scale") for batch in collector])
    collector.shutdown()
    done = data["next", "done"].squeeze(-1)
    first_end = int(done.nonzero()[0])
    assert first_end == 79  # no reset at the switch (frame 50): the episode's 80th step
    expected = data["next", "reward"][: first_end + 1].sum()
    assert torch.isclose(data["next", "episode_reward"][first_end].squeeze(), expected)
    actions = data["action"].squeeze(-1)
    held = cfg.collector.random_action_repeat
    assert torch.equal(actions[:held], actions[:1].expand(held))  # seed steps: held actions
    env.close()


def test_reward_frame_before_is_the_frame_the_action_was_taken_on():
    utils = recipe_module("utils")
    env = utils.make_environment(tiny_cfg())
    data = env.rollout(5, break_when_any_done=False)
    before = segment_steps(data, 0, utils.reward_frame(tiny_cfg()))
    after = segment_steps(data, 0, utils.reward_frame(tiny_cfg(**{"reward.frame": "after"})))
    assert (before["pixels"] == data["pixels"]).all()
    assert (before["observation"] == data["observation"]).all()
    assert (after["pixels"] == data["next", "pixels"]).all()
    assert (after["observation"] == data["next", "observation"]).all()
    steps = transitions(data, ("pixels",), pixels=True)
    assert ("next", "pixels") in steps.keys(True) and "pixels" not in steps
    env.close()  # a bad reward.frame is refused by validate_config (its one check)


def wandb_files(run_dir: Path) -> list[tuple[str, list]]:
    """``(run id, records)`` of each offline wandb directory under ``run_dir/logs``, in
    order of start, read from wandb's own files (its LevelDB-style log of
    ``wandb_internal_pb2.Record``s)."""
    from wandb.proto import wandb_internal_pb2

    files = []
    for path in sorted((run_dir / "logs" / "wandb").glob("offline-run-*/run-*.wandb")):
        data, pos, chunks, pending = path.read_bytes(), 7, [], b""  # 7: ":W&B", magic, version
        while pos + 7 <= len(data):
            if 32768 - pos % 32768 < 7:  # a block's tail too short for a header is padding
                pos += 32768 - pos % 32768
                continue
            _, length, kind = struct.unpack("<IHB", data[pos : pos + 7])
            chunk, pos = data[pos + 7 : pos + 7 + length], pos + 7 + length
            if kind in (1, 2):  # whole, or first of several
                pending = chunk
            elif kind in (3, 4):
                pending += chunk
            if kind in (1, 4):
                chunks.append(wandb_internal_pb2.Record.FromString(pending))
        files.append((path.stem.removeprefix("run-"), chunks))
    return files


def wandb_records(run_dir: Path) -> dict[str, list]:
    """The records of each offline wandb run under ``run_dir/logs``, keyed by run id."""
    runs: dict[str, list] = {}
    for run_id, records in wandb_files(run_dir):
        runs.setdefault(run_id, []).extend(records)
    return runs


def records_of(records: list, kind: str) -> list:
    """The records of one kind (``"history"``, ``"metric"``, ...)."""
    return [getattr(r, kind) for r in records if r.WhichOneof("record_type") == kind]


def history(records: list, name: str) -> list[tuple[int, float]]:
    """``(the logger's step, value)`` of every logged ``name``."""
    rows = []
    for record in records:
        if record.WhichOneof("record_type") == "history":
            items = {i.key or "/".join(i.nested_key): i.value_json for i in record.history.item}
            if name in items:
                step = items.get(name.split("/")[0] + "/step", items["_step"])
                rows.append((int(float(step)), float(items[name])))
    return rows


def test_checkpoint_and_resume_continue_counters_and_the_wandb_run(tmp_path, monkeypatch):
    """wandb (offline) gets the project, the whole config, the metrics and the query clips,
    and a resume continues the same wandb run. Measured before: the project and the config
    never reached wandb (``get_logger`` reads only ``wandb_kwargs``) and a resume started a
    new run."""
    monkeypatch.setenv("WANDB_MODE", "offline")
    monkeypatch.delenv("WANDB_API_KEY", raising=False)
    budget = ["pebble.max_feedback=32", "checkpoint.interval=200", "logger.backend=wandb"]
    budget += ["reward.normalise=true", "eval.video=true"]
    run_dir = run_recipe(tmp_path, *budget, "logger.project=pbrl_test")
    assert yaml.safe_load((run_dir / "summary.yaml").read_text())["labels"] == 24
    (first_id,) = wandb_records(run_dir)
    resumed = tmp_path / "again"
    resumed.mkdir()
    cmd = [sys.executable, str(REPO / "recipes" / "pebble_aug.py"), *TINY, *budget]
    cmd += ["collector.total_frames=600", f"resume={run_dir}", f"hydra.run.dir={resumed}"]
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=600, cwd=resumed)
    assert done.returncode == 0, done.stderr[-3000:]
    assert "resumed" in done.stdout and "at frame 400" in done.stdout
    summary = yaml.safe_load((run_dir / "summary.yaml").read_text())
    assert summary["frames"] == 600 and summary["asked"] == 32 and summary["labels"] == 32
    assert len(PreferenceBuffer(run_dir / "preferences")) == 32
    runs = wandb_records(run_dir)
    assert list(runs) == [first_id], "the resume started another wandb run"
    # offline, the resume writes a second directory of the same run; its history goes on
    # from the first's _step and it defines its metrics' frame axes again (measured before:
    # _step from 0 and no define_metric record, so wandb sync overwrote the first rows)
    (_, before), (_, after) = wandb_files(run_dir)
    steps_before = [h.step.num for h in records_of(before, "history")]
    steps_after = [h.step.num for h in records_of(after, "history")]
    assert steps_before == sorted(steps_before) and steps_after == sorted(steps_after)
    assert steps_after[0] == max(steps_before) + 1, (steps_before[-3:], steps_after[:3])
    first_row = {i.key or "/".join(i.nested_key): i.value_json
                 for i in records_of(after, "history")[0].item}  # fmt: skip
    assert first_row.get("resumes") == "1", first_row
    defined = {m.name or m.glob_name: m.step_metric for m in records_of(after, "metric")}
    assert defined.get("train/true_return") == "train/step", defined
    assert defined.get("eval/return_final") == "eval/step", defined
    records = runs[first_id]
    (run,) = [r.run for r in records if r.WhichOneof("record_type") == "run"][:1]
    assert run.project == "pbrl_test" and run.run_id == first_id
    config = {u.key: u.value_json for r in records if r.WhichOneof("record_type") == "config"
              for u in r.config.update}  # fmt: skip
    config.update({u.key: u.value_json for u in run.config.update})
    assert json.loads(config["pebble"])["max_feedback"] == 32
    assert json.loads(config["collector"])["total_frames"] in (400, 600)
    # the env's config stays the recipe's (torchrl's package list went to `env` before)
    assert json.loads(config["env"])["domain"] == "mountaincar"
    assert "torch" in json.loads(config["runtime"])
    # a sweep's runs: grouped by experiment and arm, named by seed, typed by teacher
    assert (run.run_group, run.job_type) == ("pebble_aug-custom", "simulated")
    assert run.display_name == "pebble_aug-custom-seed0"
    # media at the frame of their round (before: wandb's row count, 6, 32, 56, 80)
    clip_steps = [
        int(float(items["queries/step"]))
        for r in records
        if r.WhichOneof("record_type") == "history"
        for items in [{i.key or "/".join(i.nested_key): i.value_json for i in r.history.item}]
        if "queries/pair0/path" in items
    ]
    assert clip_steps == [200, 300, 400, 500], clip_steps
    asked = history(records, "feedback/asked")
    assert [step for step, _ in asked][-1] == 500  # the fourth round, after the resume
    assert history(records, "eval/return_final")
    clips = list(run_dir.glob("logs/wandb/offline-run-*/files/media/videos/queries/*.mp4"))
    assert len(clips) == 2 * 4  # two clips of each of the four rounds
    videos = list(run_dir.glob("logs/wandb/offline-run-*/files/media/videos/eval/*.mp4"))
    assert len(videos) == 2  # the final episode of the first run and of the resumed one
    assert (run_dir / "videos" / "eval_frame400.mp4").exists()
    assert (run_dir / "videos" / "eval_frame600.mp4").exists()
    from torchrl_pref import LearnedReward

    reward = LearnedReward.load(run_dir / "reward_model")  # what the run learned, reusable
    assert reward.ensemble.config()["frame_shape"] == [3, 84, 84]
    assert reward.stats is not None  # the run's normalisation comes with it


def ray_overrides(temp_dir: Path) -> list[str]:
    """A local Ray instance of 2 CPUs whose session files stay under ``temp_dir``."""
    return [
        "collector.backend=ray",
        "collector.ray.init.num_cpus=2",
        f"+collector.ray.init._temp_dir={temp_dir}",
    ]


@pytest.fixture
def ray_temp_dir():
    """Ray's session directory: a short path (its sockets' names are limited), removed after."""
    pytest.importorskip("ray")
    import shutil
    import tempfile

    path = Path(tempfile.mkdtemp(prefix="ray", dir="/tmp"))
    yield path
    shutil.rmtree(path, ignore_errors=True)


@pytest.mark.parametrize("domain", ["mountaincar", "quadruped_walk"])
def test_ray_collectors_take_their_seed_steps_then_follow_the_learners_weights(
    ray_temp_dir, domain
):
    """Each remote env is seeded seed + i, takes frames/N seed steps, then acts with the
    weights the learner has when the batch is asked for. On a MuJoCo domain too: Ray calls
    a collector on a worker thread, and EGL renders only on the thread that made it."""
    utils = recipe_module("utils")
    cfg = tiny_cfg(
        **{
            "env.domain": domain,
            "collector.backend": "ray",
            "collector.num_workers": 2,
            "collector.frames_per_batch": 40,
            "collector.ray.init.num_cpus": 2,
            "collector.ray.init._temp_dir": str(ray_temp_dir),
        }
    )
    env = utils.make_training_environment(cfg)
    policy, *_ = utils.make_sac_agent(cfg, env)
    collector = utils.make_collector(cfg, env, policy, total_frames=120, random_frames=40)
    batches = []
    for batch in collector:
        batches.append(batch.exclude("loc", "scale"))
        if len(batches) == 2:  # a learner's update: the actor now pushes left, always
            with torch.no_grad():
                last = policy.module[0].module[0][-1]
                last.weight.zero_()
                last.bias.fill_(-20.0)
    collector.shutdown()
    assert [b.batch_size for b in batches] == [torch.Size([2, 20])] * 3  # [envs, T]
    for i in range(2):  # env i is the env make_environment builds with seed_offset=i
        first = utils.make_environment(cfg, seed_offset=i).reset()["observation"]
        assert torch.equal(batches[0][i, 0]["observation"], first)
    assert not torch.equal(batches[0][0]["observation"], batches[0][1]["observation"])
    seed_actions, first_policy, updated = (b["action"] for b in batches)
    low, high = env.action_spec_unbatched.space.low, env.action_spec_unbatched.space.high
    assert ((seed_actions >= low) & (seed_actions <= high)).all()  # uniform in the bounds
    quarter = (high - low) / 4  # 40 uniform draws miss either end quarter with p < 1e-4
    assert (seed_actions.min() < low + quarter).all()
    assert (seed_actions.max() > high - quarter).all()
    assert not torch.allclose(first_policy, updated)
    assert torch.allclose(updated, low.expand_as(updated), atol=1e-4)  # the new weights
    env.close()


# with Ray, a local cluster starts first (~2 min on 2 cores): opt-in; the local one stays
@pytest.mark.parametrize("backend", ["local", pytest.param("ray", marks=pytest.mark.slow)])
def test_parallel_envs_keep_one_stream_each_through_checkpoint_and_resume(
    tmp_path, backend, request
):
    """collector.num_workers=2 (ParallelEnv, or two Ray collectors): segments never cross
    envs, labels and checkpoints are those of one env, and a resumed run goes on."""
    from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer

    from torchrl_pref import TrajectoryStore
    from torchrl_pref.checkpoints import RunCheckpoints

    budget = ["collector.num_workers=2", "pebble.max_feedback=32", "checkpoint.interval=200"]
    if backend == "ray":
        budget += ray_overrides(request.getfixturevalue("ray_temp_dir"))
    run_dir = run_recipe(tmp_path, *budget)
    summary = yaml.safe_load((run_dir / "summary.yaml").read_text())
    assert summary["frames"] == 400 and summary["labels"] == 24
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(100_000), batch_size=8)
    store = TrajectoryStore(100_000, holdout_every=5)
    RunCheckpoints(run_dir, capacity=100_000).load(rb, store)
    assert store.num_written == rb.write_count == 400
    segments = store.sample_segments(300, length=10, split="all")
    gaps = segments["step_id"][:, 1:] - segments["step_id"][:, :-1]
    assert (gaps == 2).all()  # two envs written time-major: a segment is one env's steps
    # ...and one env's physics: MountainCar's position moves by the next velocity
    x, v = segments["observation"][..., 0], segments["observation"][..., 1]
    inside = (x[:, 1:] > -1.19) & (x[:, 1:] < 0.59)
    assert torch.allclose((x[:, :-1] + v[:, 1:])[inside], x[:, 1:][inside], atol=1e-5)
    # the SAC buffer holds the same steps, slot for slot
    slots = torch.arange(400)
    assert torch.equal(
        rb.storage.get(slots)["observation"], store.storage.get(slots)["observation"]
    )
    resumed = tmp_path / "again"
    resumed.mkdir()
    cmd = [sys.executable, str(REPO / "recipes" / "pebble_aug.py"), *TINY]
    cmd += [*budget, "collector.total_frames=600", f"resume={run_dir}", f"hydra.run.dir={resumed}"]
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=600, cwd=resumed)
    assert done.returncode == 0, done.stderr[-3000:]
    assert "at frame 400" in done.stdout
    summary = yaml.safe_load((run_dir / "summary.yaml").read_text())
    assert summary["frames"] == 600 and summary["labels"] == 32
    store = TrajectoryStore(100_000, holdout_every=5)
    RunCheckpoints(run_dir, capacity=100_000).load(
        rb.__class__(storage=LazyTensorStorage(100_000)), store
    )
    gaps = store.sample_segments(300, length=10, split="all")["step_id"].diff(dim=-1)
    assert store.num_written == 600 and (gaps == 2).all()  # the streams went on after resume


def test_resume_never_runs_code_from_a_checkpoint(tmp_path):
    import pickle

    run_dir = run_recipe(tmp_path)
    marker = tmp_path / "pwned"

    class Payload:
        def __reduce__(self):
            return (os.system, (f"touch {marker}",))

    from torchrl_pref.data.integrity import write_manifest

    for name in ("checkpoint", "checkpoint.old"):  # both, with manifests that match
        if (run_dir / name).exists():
            (run_dir / name / "state.pt").write_bytes(pickle.dumps({"run": Payload()}))
            write_manifest(run_dir / name)
    cmd = [sys.executable, str(REPO / "recipes" / "pebble_aug.py"), *TINY]
    cmd += ["collector.total_frames=600", f"resume={run_dir}", f"hydra.run.dir={tmp_path / 'h'}"]
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=600, cwd=tmp_path)
    assert done.returncode != 0 and not marker.exists()
    assert "weights_only" in done.stderr and "refused to resume" in done.stderr


def test_sigterm_writes_a_checkpoint(tmp_path):
    import signal
    import time

    import torch

    run_dir = tmp_path / "run"
    cmd = [sys.executable, str(REPO / "recipes" / "pebble_aug.py"), *TINY]
    cmd += ["collector.total_frames=100000", "checkpoint.interval=100000", f"run_dir={run_dir}"]
    cmd += [f"hydra.run.dir={tmp_path / 'hydra'}"]
    proc = subprocess.Popen(cmd, cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    deadline = time.time() + 300
    while not (run_dir / "preferences" / "data").exists() and time.time() < deadline:
        time.sleep(0.5)  # wait until the first labels are on disk
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=300)
    assert proc.returncode == 0, err.decode()[-3000:]
    state = torch.load(run_dir / "checkpoint" / "state.pt", weights_only=True)
    assert 200 <= state["run"]["frames"] < 100000
    assert len(PreferenceBuffer(run_dir / "preferences")) == state["teacher"]["counts"]["labelled"]


def crash_mid_run(tmp_path: Path, *overrides: str, start_s: float = 300):
    """The recipe, crashing inside its loop: its exit status, its stderr, the seconds from the
    error's report to its exit (past 60 s the test fails) and whether a process it started
    outlived it (``left``).

    ``run_dir/evaluations.csv`` is a directory: the evaluation at the end of pre-training
    (frame 200 of ``TINY``, two batches collected) cannot be recorded and raises. The run
    is a session of its own, so that a hang is killed with every process it started.
    """
    import contextlib
    import signal
    import time
    from types import SimpleNamespace

    run_dir = tmp_path / "run"
    (run_dir / "evaluations.csv").mkdir(parents=True)
    cmd = [sys.executable, str(REPO / "recipes" / "pebble_aug.py"), *TINY, *overrides]
    cmd += [f"run_dir={run_dir}", f"hydra.run.dir={tmp_path / 'hydra'}"]
    err_path = tmp_path / "stderr.txt"
    with open(err_path, "w") as err, open(tmp_path / "stdout.txt", "w") as out:
        proc = subprocess.Popen(cmd, cwd=tmp_path, stdout=out, stderr=err, start_new_session=True)
    try:
        deadline = time.monotonic() + start_s
        while "IsADirectoryError" not in err_path.read_text() and proc.poll() is None:
            assert time.monotonic() < deadline, f"no crash in {start_s} s: {err_path.read_text()}"
            time.sleep(0.2)
        crashed = time.monotonic()
        try:
            proc.wait(timeout=60)
        except subprocess.TimeoutExpired:
            pytest.fail(f"still running 60 s after the crash:\n{err_path.read_text()[-3000:]}")
        seconds = time.monotonic() - crashed
        return SimpleNamespace(
            returncode=proc.returncode,
            err=err_path.read_text(),
            seconds=seconds,
            left=session_left(proc.pid),
        )
    finally:
        with contextlib.suppress(ProcessLookupError):  # what a hang left behind
            os.killpg(proc.pid, signal.SIGKILL)


def session_left(pid: int, wait_s: float = 10) -> bool:
    """Whether a process of session ``pid`` is still alive ``wait_s`` seconds on."""
    import time

    deadline = time.monotonic() + wait_s
    while time.monotonic() < deadline:
        try:
            os.killpg(pid, 0)
        except ProcessLookupError:
            return False
        time.sleep(0.2)
    return True


# with Ray, a local cluster starts first (~2 min on 2 cores): opt-in; the local one stays
@pytest.mark.parametrize("backend", ["local", pytest.param("ray", marks=pytest.mark.slow)])
def test_a_crash_with_parallel_envs_exits_with_its_error(tmp_path, backend, request):
    """A crash inside the loop closes the collector and the envs: ParallelEnv's workers (or
    Ray's collectors) no longer keep the interpreter's exit waiting on them."""
    overrides = ["collector.num_workers=2"]
    if backend == "ray":
        overrides += ray_overrides(request.getfixturevalue("ray_temp_dir"))
    start_s = 480 if backend == "ray" else 300  # to the crash: Ray's start takes minutes
    run = crash_mid_run(tmp_path, *overrides, start_s=start_s)
    assert run.returncode != 0 and run.seconds < 60
    assert f"IsADirectoryError: [Errno 21] Is a directory: '{tmp_path / 'run'}" in run.err
    assert "record_evaluation" in run.err and "During handling" not in run.err  # unmasked
    assert backend == "ray" or not run.left  # the env workers were joined, not orphaned


def test_a_crash_with_the_human_teacher_exits_and_stops_its_page(tmp_path):
    """The labelling page's server (a thread of the run) neither keeps the run alive after a
    crash nor leaves its port taken."""
    import re
    import socket

    run = crash_mid_run(tmp_path, "teacher=human", "teacher.port=0")
    assert run.returncode != 0 and run.seconds < 60 and not run.left
    assert "IsADirectoryError" in run.err
    out = (tmp_path / "stdout.txt").read_text()
    (port,) = re.findall(r"labelling page: http://127\.0\.0\.1:(\d+)/", out)
    with socket.socket() as s:
        assert s.connect_ex(("127.0.0.1", int(port))) != 0  # nothing serves it any more


@pytest.mark.parametrize(
    "preset, expected",
    [
        ("quadruped_walk", {"pebble.num_interact": 30000, "optim.lr": 1e-4, "reward.epochs": 50}),
        ("sweep_into", {"pebble.max_feedback": 10000, "pebble.feedback_per_round": 50}),
        ("mountaincar", {"pebble.max_feedback": 1000, "pebble.unsupervised_frames": 9000}),
    ],
)
def test_presets_compose(preset, expected):
    from hydra import compose, initialize_config_dir

    recipe_module("schema")  # registers the config's schema, as the recipe's import does
    from omegaconf import OmegaConf

    with initialize_config_dir(str(REPO / "recipes" / "config"), version_base="1.3"):
        cfg = compose(config_name=preset, overrides=["seed=3"])
    assert cfg.env.domain == preset and cfg.seed == 3
    assert cfg.reward.members == 3 and cfg.pebble.segment == 50  # shared PEBBLE settings
    for key, value in expected.items():
        assert OmegaConf.select(cfg, key) == value, key


@pytest.mark.parametrize("activation", ["relu", "tanh"])
def test_actor_and_critic_use_the_configured_activation(activation):
    import torch

    utils = recipe_module("utils")
    assert set(utils.ACTIVATIONS) == {"relu", "tanh"}  # the schema's choices
    cfg = tiny_cfg(**{"policy.activation": activation, "policy.hidden": [16, 16]})
    env = utils.make_environment(cfg, pixels=False)
    _, actor, qvalue, _ = utils.make_sac_agent(cfg, env)
    wanted, other = (torch.nn.ReLU, torch.nn.Tanh)[:: 1 if activation == "relu" else -1]
    for net in (actor, qvalue):
        kinds = [type(m) for m in net.modules()]
        assert kinds.count(wanted) == 2 and other not in kinds
    env.close()


def test_demo_preset_composes_with_either_teacher():
    from hydra import compose, initialize_config_dir

    recipe_module("schema")  # registers the config's schema, as the recipe's import does

    with initialize_config_dir(str(REPO / "recipes" / "config"), version_base="1.3"):
        demo = compose(config_name="demo")
        human = compose(config_name="demo", overrides=["teacher=human"])
    assert demo.env.domain == "mountaincar" and demo.policy.obs == "state"
    assert demo.teacher.kind == "simulated" and demo.pebble.max_feedback <= 300
    assert human.teacher.kind == "human" and human.teacher.host == "127.0.0.1"


def recipe_module(name):
    sys.path.insert(0, str(REPO / "recipes"))
    import importlib

    return importlib.import_module(name)


def pixel_cfg():
    from omegaconf import OmegaConf

    cfg = OmegaConf.load(REPO / "recipes" / "config" / "pebble_aug.yaml")
    cfg.policy.obs, cfg.env.size, cfg.env.grayscale = "pixels", 48, True
    return cfg


def test_pixel_policy_trains_its_encoder_through_the_critic_only():
    import torch

    from torchrl_pref.objectives.sac import pixel_sac_losses

    utils = recipe_module("utils")
    cfg = pixel_cfg()
    env = utils.make_environment(cfg)
    policy, actor, qvalue, encoder = utils.make_sac_agent(cfg, env)
    loss, _ = utils.make_loss_module(cfg, actor, qvalue)
    data = env.rollout(20, policy, break_when_any_done=False)
    assert data["embedding"].shape == (20, cfg.policy.feature_dim)  # the collector's policy
    batch = data.select("pixels", "action", ("next", "pixels"), ("next", "done"))
    batch["next", "terminated"] = data["next", "terminated"]
    batch["next", "reward"] = torch.randn(20, 1)
    loss_actor, loss_qvalue, loss_alpha = pixel_sac_losses(loss, encoder, batch.clone())
    params = list(encoder.parameters())
    actor_grads = torch.autograd.grad(loss_actor, params, allow_unused=True)
    assert all(g is None for g in actor_grads)  # DrQ: the actor reads detached features
    critic_grads = torch.autograd.grad(loss_qvalue, params, allow_unused=True)
    assert all(g is not None and g.abs().sum() > 0 for g in critic_grads)
    assert loss_alpha.requires_grad and loss_alpha.ndim == 0
    env.close()


@pytest.mark.slow  # ~3 min: the pixel policy's whole run (its encoder's training: the unit test)
def test_pixel_policy_runs_and_checkpoints_its_encoder(tmp_path):
    import torch

    run_dir = run_recipe(tmp_path, "policy.obs=pixels", "env.size=48", "env.grayscale=true")
    summary = yaml.safe_load((run_dir / "summary.yaml").read_text())
    assert summary["frames"] == 400 and summary["labels"] == 16
    assert all(math.isfinite(v) for v in read_scalar(run_dir, "train/loss_qvalue"))
    state = torch.load(run_dir / "checkpoint" / "state.pt", weights_only=True)
    assert any(k.startswith("module.convs") for k in state["encoder"])


def test_seed_steps_hold_their_random_actions():
    import torch
    from omegaconf import OmegaConf

    utils = recipe_module("utils")
    cfg = OmegaConf.load(REPO / "recipes" / "config" / "pebble_aug.yaml")
    cfg.collector.frames_per_batch, cfg.collector.random_action_repeat = 100, 10
    env = utils.make_environment(cfg)
    policy, *_ = utils.make_sac_agent(cfg, env)
    collector = utils.make_collector(cfg, env, policy, total_frames=300, random_frames=200)
    batches = [data.reshape(-1) for data in collector]
    collector.shutdown()
    assert [b.numel() for b in batches] == [100, 100, 100]
    seed = torch.cat([b["action"] for b in batches[:2]]).squeeze(-1)
    changes = (seed[1:] != seed[:-1]).sum().item()
    assert 15 <= changes <= 22  # one new action per 10 steps (and at episode starts)
    policy_actions = batches[2]["action"].squeeze(-1)
    assert (policy_actions[1:] != policy_actions[:-1]).float().mean() > 0.9  # the policy's own
    env.close()


def _cuda_available() -> bool:
    import torch

    return torch.cuda.is_available()


@pytest.mark.gpu
@pytest.mark.skipif(not _cuda_available(), reason="no CUDA device")
@pytest.mark.parametrize("obs", ["state", "pixels"])
def test_recipe_runs_on_cuda(tmp_path, obs):
    run_dir = run_recipe(tmp_path, "device=cuda", f"policy.obs={obs}", "reward.normalise=true")
    summary = yaml.safe_load((run_dir / "summary.yaml").read_text())
    assert summary["frames"] == 400 and summary["labels"] == 16
    assert all(math.isfinite(v) for v in read_scalar(run_dir, "reward/loss_ce"))


def test_a_run_at_the_demo_scale_is_told_what_the_docs_measured(tmp_path):
    report = recipe_module("report")
    aggregates = tmp_path / "demo_aggregates.csv"
    aggregates.write_text(
        "group,runs,final_iqm,final_low,final_high,runs_at_80_or_more\n"
        "aug_moving/goal,10,70.1,15.9,90.6,5\n"
        "pebble/goal,10,59.2,-23.4,88.7,4\n"
        "pebble/oracle,5,80.0,60.0,90.0,3\n"
        "sac_true,5,92.0,90.0,93.0,5\n"
    )
    from omegaconf import OmegaConf

    cfg = OmegaConf.create(
        {
            "env": {"domain": "mountaincar"},
            "collector": {"total_frames": 30_000},  # the demo's (recipes/config/demo.yaml)
            "teacher": {"kind": "simulated", "preset": "goal"},
        }
    )
    (line,) = report.documented_results(cfg, aggregates)
    assert "teacher 'goal'" in line and "PEBBLE + augmentation (moving) 70.1 [15.9, 90.6]" in line
    assert ">= 80 in 4 of 10" in line and "SAC, true reward (ceiling) 92.0" in line
    assert "80.0" not in line  # the oracle arm is another teacher's
    cfg.collector.total_frames = 400
    assert "Compare with docs/results.md" in report.documented_results(cfg, aggregates)[0]


# Ray's launcher starts a local cluster (minutes on 2 cores): opt-in, the joblib one stays
@pytest.mark.parametrize("launcher", ["local", pytest.param("ray_cluster", marks=pytest.mark.slow)])
def test_a_seed_sweep_runs_on_a_hydra_launcher(tmp_path, launcher, request):
    """Two tiny jobs of a multirun: joblib here (hydra/launcher=local) or Ray tasks on a
    local Ray instance (hydra/launcher=ray_cluster), each run finished with its labels."""
    cmd = [sys.executable, str(REPO / "recipes" / "pebble_aug.py"), "-m", *TINY]
    cmd += [f"hydra/launcher={launcher}", "seed=0,1", "threads=1"]
    cmd += [f"run_dir={tmp_path}/runs/seed${{seed}}", f"hydra.sweep.dir={tmp_path / 'sweep'}"]
    env = {k: v for k, v in os.environ.items() if k != "RAY_ADDRESS"}
    if launcher == "ray_cluster":
        temp_dir = request.getfixturevalue("ray_temp_dir")
        cmd += ["hydra.launcher.ray.init.num_cpus=2"]
        cmd += [f"+hydra.launcher.ray.init._temp_dir={temp_dir}"]
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=600, cwd=tmp_path, env=env)
    assert done.returncode == 0, done.stderr[-3000:]
    expected = {"local": "Joblib.Parallel", "ray_cluster": "Ray Launcher is launching 2 jobs"}
    assert expected[launcher] in done.stdout + done.stderr
    for seed in (0, 1):
        run_dir = tmp_path / "runs" / f"seed{seed}"
        summary = yaml.safe_load((run_dir / "summary.yaml").read_text())
        assert summary["frames"] == 400 and summary["labels"] == 16
        assert len(PreferenceBuffer(run_dir / "preferences")) == 16


def test_the_slurm_launcher_config_composes():
    """No Slurm here: hydra/launcher=slurm composes into submitit's Slurm launcher."""
    pytest.importorskip("hydra_plugins.hydra_submitit_launcher")
    from hydra import compose, initialize_config_dir

    recipe_module("schema")  # registers the config's schema, as the recipe's import does

    with initialize_config_dir(str(REPO / "recipes" / "config"), version_base="1.3"):
        cfg = compose(
            "pebble_aug",
            overrides=["hydra/launcher=slurm", "hydra.launcher.partition=gpu"],
            return_hydra_config=True,
        )
    launcher = cfg.hydra.launcher
    assert launcher._target_.endswith("SlurmLauncher")
    assert (launcher.partition, launcher.gpus_per_node, launcher.cpus_per_task) == ("gpu", 1, 8)


MEASURED = """
import runpy, sys
import torchrl_pref.feedback.reward_trainer as trainer
import torchrl_pref.modules.reward as reward
# what either measurement (the trainer's step, the net's) of this test's machine says
seconds = {{"float32": 1.0, "bfloat16": {bf16}}}
trainer.time_precisions = lambda step, device, repeats=3: seconds
reward.measure_precisions = lambda *args, **kwargs: seconds
sys.argv = [{script!r}, *{argv!r}]
runpy.run_path({script!r}, run_name="__main__")
"""


def run_measured(tmp_path: Path, bf16: float, *argv: str) -> subprocess.CompletedProcess:
    """The recipe on the native-bf16 branch, where its step measured bf16 at ``bf16``x."""
    script = str(REPO / "recipes" / "pebble_aug.py")
    code = MEASURED.format(bf16=bf16, script=script, argv=list(argv))
    env = {**os.environ, "TORCHRL_PREF_NATIVE_BF16": "1"}
    env["TORCHRL_PREF_CACHE_DIR"] = str(tmp_path / f"cache_{bf16}")  # each decides afresh
    return subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=600, cwd=tmp_path,
        env=env,
    )  # fmt: skip


def test_a_resume_runs_the_precision_its_run_chose(tmp_path):
    """One precision per run, on the native-bf16 branch every bf16 GPU takes: the first round
    measures (bf16 faster here), a resume whose machine would now pick float32 keeps bf16,
    and the saved reward says so. Measured before (471306d, a Zen 5 CPU): the resume's first
    relabel measured again under no_grad and crashed."""
    run_dir = tmp_path / "run"
    argv = [*TINY, "checkpoint.interval=200", f"run_dir={run_dir}"]
    first = run_measured(tmp_path, 0.5, *argv, f"hydra.run.dir={tmp_path / 'h1'}")
    assert first.returncode == 0, first.stderr[-3000:]
    assert "reward nets in bfloat16" in first.stdout
    assert yaml.safe_load((run_dir / "summary.yaml").read_text())["reward_precision"] == "bfloat16"
    again = [*TINY, "collector.total_frames=600", f"resume={run_dir}"]
    resumed = run_measured(tmp_path, 3.0, *again, f"hydra.run.dir={tmp_path / 'h2'}")
    assert resumed.returncode == 0, resumed.stderr[-3000:]
    summary = yaml.safe_load((run_dir / "summary.yaml").read_text())
    assert summary["frames"] == 600 and summary["reward_precision"] == "bfloat16"
    saved = json.loads((run_dir / "reward_model" / "config.json").read_text())
    assert saved["resolved_precision"] == "bfloat16"
    # a resume that names another precision is refused by its key
    longer = [*TINY, "collector.total_frames=700", f"resume={run_dir}"]
    other = run_measured(tmp_path, 3.0, *longer, "reward.precision=float32",
                         f"hydra.run.dir={tmp_path / 'h4'}")  # fmt: skip
    assert other.returncode != 0 and "reward.precision=float32" in other.stderr
    # a fresh run on the same machine would have chosen the other: the test can tell
    fresh = run_measured(tmp_path, 3.0, *TINY, f"run_dir={tmp_path / 'fresh'}",
                         f"hydra.run.dir={tmp_path / 'h3'}")  # fmt: skip
    assert fresh.returncode == 0, fresh.stderr[-3000:]
    assert (
        yaml.safe_load((tmp_path / "fresh" / "summary.yaml").read_text())["reward_precision"]
        == "float32"
    )


def train_in_process(*overrides: str) -> None:
    """The recipe's ``main`` in this process (its config validated, then ``train``), on
    ``TINY`` and ``overrides``: for what it refuses before it builds an env or writes a byte."""
    from contextlib import ExitStack

    from hydra import compose, initialize_config_dir

    recipe = recipe_module("pebble_aug")
    with initialize_config_dir(str(REPO / "recipes" / "config"), version_base="1.3"):
        cfg = compose(config_name="pebble_aug", overrides=[*TINY, *overrides])
    cfg = recipe.run_config(cfg, [*TINY, *overrides])
    with ExitStack() as closing:
        recipe.train(cfg, closing)


def tree(root: Path) -> dict[str, bytes]:
    """Every name under ``root`` and its bytes (a link: its target)."""
    return {
        str(p.relative_to(root)): os.readlink(p).encode() if p.is_symlink()
        else p.read_bytes() if p.is_file() else b"/"
        for p in sorted(root.rglob("*"))
    }  # fmt: skip


def a_run_holding(run_dir: Path, held: str) -> None:
    """``run_dir`` holding one thing a run leaves (labels: a buffer of the TINY budget)."""
    from tests._synthetic import make_pairs

    run_dir.mkdir(parents=True)
    if held == "preferences":
        PreferenceBuffer(run_dir / "preferences", capacity=16).extend(make_pairs(0, 8))
    elif held == "checkpoint":
        (run_dir / "checkpoint").mkdir()
        (run_dir / "checkpoint" / "state.pt").write_bytes(b"the run's")
    else:
        (run_dir / held).write_text("frames: 300\nfinal_eval_return: null\n")


@pytest.mark.parametrize("held", ["checkpoint", "preferences", "summary.yaml"])
def test_a_fresh_start_into_a_run_is_refused_naming_it(tmp_path, held):
    """No ``resume=``, a ``run_dir`` that holds a run: refused before anything is written.
    Measured before: the fresh run reopened the run's preference buffer (its labels evicted
    by the new ones, a budget of another size refused only then) and replaced its
    checkpoints and summary, without a word."""
    import re

    run_dir = tmp_path / "run"
    a_run_holding(run_dir, held)
    before = tree(run_dir)
    match = rf"{re.escape(str(run_dir))} holds a run \({re.escape(held)}\).*resume=.*overwrite=true"
    with pytest.raises(FileExistsError, match=match):
        train_in_process(f"run_dir={run_dir}")
    assert tree(run_dir) == before


def test_skip_finished_still_skips_a_finished_run_and_refuses_an_unfinished_one(tmp_path, caplog):
    """A sweep's ``skip_finished=true``: a finished run is skipped (as before), an
    unfinished one is no longer started over silently. Measured before: the unfinished
    run's directory was overwritten by a fresh run."""
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    (run_dir / "summary.yaml").write_text("frames: 400\nfinal_eval_return: 1.5\n")
    before = tree(run_dir)
    with caplog.at_level(logging.INFO):
        train_in_process(f"run_dir={run_dir}", "skip_finished=true")
    assert "already finished 400 frames: skipped" in caplog.text
    assert tree(run_dir) == before
    (run_dir / "summary.yaml").write_text("frames: 300\nfinal_eval_return: null\n")
    before = tree(run_dir)
    with pytest.raises(FileExistsError, match=r"holds a run \(summary\.yaml\)"):
        train_in_process(f"run_dir={run_dir}", "skip_finished=true")
    assert tree(run_dir) == before


def test_overwrite_removes_the_run_the_recipe_wrote_and_nothing_else(tmp_path, monkeypatch):
    """``overwrite=true``: the run's files go before the new run builds anything; a file
    of the user's in the directory stays."""
    recipe = recipe_module("pebble_aug")
    run_dir = tmp_path / "run"
    a_run_holding(run_dir, "preferences")
    for name in ("checkpoint", "stores/replay_buffer", "logs/pebble_aug/scalars"):
        (run_dir / name).mkdir(parents=True)
    for name in ("summary.yaml", "evaluations.csv", "config.yaml", "notes.txt"):
        (run_dir / name).write_text("x")

    class Built(Exception):
        pass

    def built(cfg):
        raise Built(sorted(p.name for p in run_dir.iterdir()))

    monkeypatch.setattr(recipe, "make_training_environment", built)
    with pytest.raises(Built) as seen:
        train_in_process(f"run_dir={run_dir}", "overwrite=true")
    assert seen.value.args[0] == ["notes.txt"]


def test_an_evaluation_is_never_appended_through_a_link(tmp_path):
    """Measured before: ``evaluations.csv`` linked to a file outside got the rows."""
    from torchrl_pref.data.integrity import IntegrityError

    report = recipe_module("report")
    run_dir, outside = tmp_path / "run", tmp_path / "outside"
    run_dir.mkdir()
    outside.mkdir()
    (outside / "evaluations.csv").write_text("someone else's\n")
    (run_dir / "evaluations.csv").symlink_to(outside / "evaluations.csv")
    with pytest.raises(IntegrityError, match=r"evaluations\.csv is a symbolic link"):
        report.record_evaluation(run_dir, 100, "periodic", {"eval/return": 1.0})
    assert (outside / "evaluations.csv").read_text() == "someone else's\n"


def test_a_diverged_model_rewards_no_new_step():
    """The learned reward of the steps collected after a round: a NaN one (a diverged
    model) is refused before it reaches the SAC buffer. Measured before: written as is."""
    from tensordict import TensorDict

    from torchrl_pref import RewardEnsemble

    recipe = recipe_module("pebble_aug")
    torch.manual_seed(0)
    ensemble = RewardEnsemble((1, 16, 16), action_dim=1, num_members=2, encoder="drq",
                              feature_dim=8, precision="float32")  # fmt: skip
    data = TensorDict(
        pixels=torch.randint(0, 255, (5, 1, 16, 16), dtype=torch.uint8),
        action=torch.rand(5, 1),
        batch_size=[5],
    )
    rewards = recipe.new_step_rewards(ensemble, data, ("pixels",), (0.5, 2.0))
    assert rewards.shape == (5,) and torch.isfinite(rewards).all()
    with torch.no_grad():
        next(ensemble.parameters()).fill_(float("nan"))
    with pytest.raises(ValueError, match=r"5 of 5 learned rewards of new steps are not finite"):
        recipe.new_step_rewards(ensemble, data, ("pixels",), (0.5, 2.0))


def test_hydra_s_files_go_into_the_run_not_the_working_directory(tmp_path):
    """Measured before: every run wrote Hydra's ``outputs/<date>/<time>/`` into the cwd."""
    cwd = tmp_path / "cwd"
    run_dir = cwd / "run"
    cwd.mkdir()
    cmd = [sys.executable, str(REPO / "recipes" / "pebble_aug.py"), *TINY, f"run_dir={run_dir}"]
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=600, cwd=cwd)
    assert done.returncode == 0, done.stderr[-3000:]
    assert sorted(p.name for p in cwd.iterdir()) == ["run"]
    assert (run_dir / "hydra" / ".hydra" / "config.yaml").exists()
    assert (run_dir / "hydra" / "pebble_aug.log").exists()


def test_a_resume_runs_its_saved_config_and_refuses_a_changed_one(tmp_path):
    """``resume=`` continues the run as it was started. Measured before: resuming with
    ``seed=7`` and another ``optim.lr`` changed both silently and overwrote config.yaml,
    and a resume without the run's overrides ran the composed defaults."""
    run_dir = run_recipe(tmp_path, "collector.total_frames=200", "checkpoint.interval=100")
    saved = (run_dir / "config.yaml").read_bytes()
    recipe = [sys.executable, str(REPO / "recipes" / "pebble_aug.py")]
    changed = [*TINY, f"resume={run_dir}", "seed=7", "optim.lr=0.001", "threads=1"]
    done = subprocess.run(
        [*recipe, *changed, f"hydra.run.dir={tmp_path / 'h1'}"],
        capture_output=True, text=True, timeout=600, cwd=tmp_path,
    )  # fmt: skip
    assert done.returncode != 0
    assert "seed=7 (the run has 0)" in done.stderr and "optim.lr=0.001" in done.stderr
    assert "threads" not in done.stderr.split("changes")[1].split(". Leave")[0]  # allowed
    assert (run_dir / "config.yaml").read_bytes() == saved
    # nothing but the run and a longer budget: the run's own config goes on
    done = subprocess.run(
        [*recipe, f"resume={run_dir}", "collector.total_frames=300",
         f"hydra.run.dir={tmp_path / 'h2'}"],
        capture_output=True, text=True, timeout=600, cwd=tmp_path,
    )  # fmt: skip
    assert done.returncode == 0, done.stderr[-3000:]
    config = yaml.safe_load((run_dir / "config.yaml").read_text())
    assert config["collector"]["total_frames"] == 300
    assert config["pebble"]["segment"] == 10 and config["reward"]["epochs"] == 1  # TINY's
    assert yaml.safe_load((run_dir / "summary.yaml").read_text())["frames"] == 300


def test_a_new_policy_trains_on_a_saved_reward_and_its_frames_are_checked(tmp_path):
    """``reward.load=PATH``: SAC on a run's saved reward, no feedback; a run whose frames
    differ from those the reward was trained on is refused, naming the key."""
    run_dir = run_recipe(tmp_path)
    model = run_dir / "reward_model"
    assert json.loads((model / "config.json").read_text())["frame_recipe"]["size"] == 84
    recipe = [sys.executable, str(REPO / "recipes" / "pebble_aug.py"), *TINY]
    reuse = tmp_path / "reuse"
    done = subprocess.run(
        [*recipe, f"reward.load={model}", f"run_dir={reuse}", f"hydra.run.dir={tmp_path / 'h1'}"],
        capture_output=True, text=True, timeout=600, cwd=tmp_path,
    )  # fmt: skip
    assert done.returncode == 0, done.stderr[-3000:]
    summary = yaml.safe_load((reuse / "summary.yaml").read_text())
    assert summary["frames"] == 400 and summary["asked"] == 0 and summary["labels"] == 0
    assert not (reuse / "reward_model").exists()  # nothing was trained: nothing to save
    other = subprocess.run(
        [*recipe, f"reward.load={model}", "env.size=48", f"run_dir={tmp_path / 'other'}",
         f"hydra.run.dir={tmp_path / 'h2'}"],
        capture_output=True, text=True, timeout=600, cwd=tmp_path,
    )  # fmt: skip
    assert other.returncode != 0 and "size: 84 there, 48 here" in other.stderr


#: One env of each family by name, none of the three presets.
NAMED_ENVS = ["gym:Pendulum-v1", "dm_control:cartpole-swingup", "metaworld:reach-v3"]


@pytest.mark.parametrize("domain", NAMED_ENVS)
def test_recipe_runs_an_env_named_by_its_family(tmp_path, domain):
    """``env.domain`` takes any Gymnasium id, dm_control domain-task or Meta-World task:
    PEBBLE with the augmentation on its rendered frames, two rounds of labels."""
    run_dir = run_recipe(tmp_path, f"env.domain={domain}", "env.size=48")
    summary = yaml.safe_load((run_dir / "summary.yaml").read_text())
    assert summary["frames"] == 400 and summary["labels"] == 16
    saved = json.loads((run_dir / "reward_model" / "config.json").read_text())
    assert saved["frame_recipe"]["domain"] == domain and saved["kwargs"]["frame_shape"][1:] == [
        48,
        48,
    ]


def test_wandb_goes_online_as_wandb_decides(tmp_path, monkeypatch):
    """``WANDB_MODE`` when set; else a key, from the environment or ``wandb login``'s
    ~/.netrc. Measured before: a user logged in with ``wandb login`` got offline runs."""
    utils = recipe_module("utils")
    monkeypatch.setenv("HOME", str(tmp_path))
    monkeypatch.delenv("WANDB_API_KEY", raising=False)
    monkeypatch.delenv("WANDB_MODE", raising=False)
    monkeypatch.delenv("NETRC", raising=False)
    assert not utils.wandb_online()  # no key anywhere: offline, never waiting on a login
    netrc = tmp_path / ".netrc"
    netrc.write_text("machine api.wandb.ai\n  login user\n  password " + "k" * 40 + "\n")
    netrc.chmod(0o600)
    assert utils.wandb_online()  # `wandb login` wrote the key
    monkeypatch.setenv("WANDB_MODE", "offline")
    assert not utils.wandb_online()
    monkeypatch.setenv("WANDB_MODE", "online")
    netrc.unlink()
    assert utils.wandb_online()


def test_the_recipe_runs_as_the_installed_command(tmp_path):
    """``torchrl-pref-pebble`` (the package's console script: recipes/ installed as
    ``torchrl_pref_recipes``) composes the same configs from any directory."""
    command = Path(sys.executable).parent / "torchrl-pref-pebble"
    done = subprocess.run(
        [str(command), "--config-name", "sweep_into_cpu", "--cfg", "job"],
        capture_output=True, text=True, timeout=300, cwd=tmp_path,
    )  # fmt: skip
    assert done.returncode == 0, done.stderr[-2000:]
    job = yaml.safe_load(done.stdout)
    assert job["env"]["domain"] == "sweep_into" and job["logger"]["exp_name"] == "sweep_into_cpu"
    assert not (tmp_path / "outputs").exists()
