"""Tests of torchrl_pref.transforms.learned_reward (LearnedReward), TorchRL's transform battery
and the reward a saved run gives a plain TorchRL collector."""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import LazyTensorStorage, ReplayBuffer, TensorDictReplayBuffer
from torchrl.envs import Compose, RenameTransform, SerialEnv, TransformedEnv
from torchrl.envs.utils import check_env_specs

from tests._envs import MovingSquareEnv
from torchrl_pref import LearnedReward, RewardEnsemble, TrajectoryStore, relabel
from torchrl_pref.data.integrity import IntegrityError

FRAME = (3, 36, 36)  # the Nature CNN's smallest frames
STATS = (0.25, 3.0)


def Square() -> MovingSquareEnv:
    return MovingSquareEnv(size=FRAME[-1])


@pytest.fixture(scope="module")
def ensemble():
    torch.manual_seed(0)
    return RewardEnsemble(FRAME, num_members=2, feature_dim=32, hidden_dim=16).eval()


@pytest.fixture(scope="module")
def action_ensemble():
    torch.manual_seed(1)
    return RewardEnsemble(FRAME, action_dim=2, num_members=2, feature_dim=32, hidden_dim=16)


def mean_reward(ensemble, frames, actions=None, stats=STATS):
    with torch.no_grad():
        rewards = ensemble(frames, actions).mean(-1)
    return ((rewards - stats[0]) / stats[1]).unsqueeze(-1)


class TestLearnedReward:
    def test_single_trans_env_check(self, ensemble):
        check_env_specs(TransformedEnv(Square(), LearnedReward(ensemble, STATS)))

    def test_serial_trans_env_check(self, ensemble):
        env = SerialEnv(2, lambda: TransformedEnv(Square(), LearnedReward(ensemble)))
        try:
            check_env_specs(env)
        finally:
            env.close()

    def test_parallel_trans_env_check(self, ensemble, maybe_fork_ParallelEnv):
        env = maybe_fork_ParallelEnv(2, lambda: TransformedEnv(Square(), LearnedReward(ensemble)))
        try:
            check_env_specs(env)
        finally:
            env.close()

    def test_trans_serial_env_check(self, ensemble):
        env = TransformedEnv(SerialEnv(2, Square), LearnedReward(ensemble, STATS))
        try:
            check_env_specs(env)
            rollout = env.rollout(5)
            assert rollout["next", "reward"].shape == (2, 5, 1)
            expected = mean_reward(ensemble, rollout["pixels"])
            torch.testing.assert_close(rollout["next", "reward"], expected)
        finally:
            env.close()

    def test_trans_parallel_env_check(self, ensemble, maybe_fork_ParallelEnv):
        env = TransformedEnv(maybe_fork_ParallelEnv(2, Square), LearnedReward(ensemble))
        try:
            check_env_specs(env)
        finally:
            env.close()

    @pytest.mark.parametrize("frame", ["before", "after"])
    def test_transform_env(self, ensemble, frame):
        """The reward of step t is r(frame t) with ``before``, r(frame t + 1) with ``after``."""
        env = TransformedEnv(Square(), LearnedReward(ensemble, STATS, frame=frame))
        env.set_seed(0)
        rollout = env.rollout(12)
        frames = rollout["pixels"] if frame == "before" else rollout["next", "pixels"]
        torch.testing.assert_close(rollout["next", "reward"], mean_reward(ensemble, frames))
        assert rollout["next", "reward"].dtype == torch.float32

    def test_reads_the_action_when_the_ensemble_does(self, action_ensemble):
        env = TransformedEnv(Square(), LearnedReward(action_ensemble, STATS))
        env.set_seed(0)
        rollout = env.rollout(6)
        expected = mean_reward(action_ensemble, rollout["pixels"], rollout["action"])
        torch.testing.assert_close(rollout["next", "reward"], expected)
        assert LearnedReward(action_ensemble).in_keys == ["pixels", "action"]

    def test_transform_compose(self, ensemble):
        """Behind a rename, the env's own reward is kept beside the learned one."""
        env = TransformedEnv(
            Square(),
            Compose(
                RenameTransform(["reward"], ["true_reward"], create_copy=True),
                LearnedReward(ensemble, STATS),
            ),
        )
        env.set_seed(0)
        rollout = env.rollout(8)
        positions = rollout["next", "position"][:, 1:] / 36
        torch.testing.assert_close(rollout["next", "true_reward"], positions)
        torch.testing.assert_close(
            rollout["next", "reward"], mean_reward(ensemble, rollout["pixels"])
        )

    def test_transform_no_env(self, ensemble):
        steps = TensorDict(
            pixels=torch.randint(0, 256, (4, 3, *FRAME), dtype=torch.uint8), batch_size=[4, 3]
        )
        out = LearnedReward(ensemble, STATS)(steps)
        torch.testing.assert_close(out["next", "reward"], mean_reward(ensemble, steps["pixels"]))

    @pytest.mark.parametrize("rbclass", [ReplayBuffer, TensorDictReplayBuffer])
    def test_transform_rb(self, ensemble, rbclass):
        """As a replay buffer's transform: sampled transitions get the learned reward."""
        data = TransformedEnv(Square()).rollout(20)
        rb = rbclass(
            storage=LazyTensorStorage(50),
            transform=LearnedReward(ensemble, STATS),
            batch_size=8,
        )
        rb.extend(data)
        sample = rb.sample()
        torch.testing.assert_close(
            sample["next", "reward"], mean_reward(ensemble, sample["pixels"])
        )
        stored = rb.storage.get(torch.arange(20))
        assert torch.equal(stored["next", "reward"], data["next", "reward"])  # kept as collected

    def test_transform_model(self, ensemble):
        """Its weights are the ensemble's: one module, moved and saved with the env."""
        transform = LearnedReward(ensemble)
        assert {n for n, _ in transform.named_parameters()} == {
            f"ensemble.{n}" for n, _ in ensemble.named_parameters()
        }

    def test_transform_inverse(self, ensemble):
        td = TensorDict(action=torch.ones(3, 2), batch_size=[3])
        assert LearnedReward(ensemble).inv(td.clone())["action"].equal(td["action"])

    @pytest.mark.parametrize("stats", [(0.0, 0.0), (float("nan"), 1.0), (0.0, -1.0)])
    def test_bad_stats_are_refused(self, ensemble, stats):
        with pytest.raises(ValueError, match="stats must be a finite"):
            LearnedReward(ensemble, stats)

    def test_bad_frame_is_refused(self, ensemble):
        with pytest.raises(ValueError, match="frame must be 'before' or 'after'"):
            LearnedReward(ensemble, frame="during")


def test_a_fresh_auto_ensemble_rewards_a_no_grad_rollout_on_either_kind_of_cpu(bf16_branch):
    """A collector steps the env under ``torch.no_grad()``: the transform's first step
    resolves an untrained ``"auto"`` ensemble there, measuring where bf16 is native
    (forced here on any CPU), float32 elsewhere, and rewards in what it chose (with
    the action it reads)."""
    from tests._hardware import twin_in

    torch.manual_seed(2)
    fresh = RewardEnsemble(FRAME, action_dim=2, num_members=2, feature_dim=32, hidden_dim=16)
    env = TransformedEnv(Square(), LearnedReward(fresh, STATS))
    env.set_seed(0)
    with torch.no_grad():
        rollout = env.rollout(6)
    chosen = fresh.compute_precision()
    native = bf16_branch == "native_bf16"
    assert chosen in (("float32", "bfloat16") if native else ("float32",))
    expected = mean_reward(twin_in(fresh, chosen), rollout["pixels"], rollout["action"])
    torch.testing.assert_close(rollout["next", "reward"], expected, rtol=0, atol=1e-6)


def test_a_saved_reward_refuses_a_mismatch_or_a_newer_format(tmp_path, ensemble):
    path = ensemble.save(tmp_path / "model", stats=STATS)
    loaded = LearnedReward.load(path)
    assert loaded.stats == STATS and loaded.ensemble.config() == ensemble.config()
    config = json.loads((path / "config.json").read_text())
    config["kwargs"]["hidden_dim"] = 8  # the weights no longer fit
    (path / "config.json").write_text(json.dumps(config))
    with pytest.raises(IntegrityError, match=r"config\.json (differs|has)"):
        RewardEnsemble.load(path)  # the manifest sees the edit first
    from torchrl_pref.data.integrity import write_manifest

    write_manifest(path)
    with pytest.raises(IntegrityError, match=r"weights\.pt does not fit the net"):
        RewardEnsemble.load(path)
    config["kwargs"]["hidden_dim"] = 16
    config["format_version"] = 99
    (path / "config.json").write_text(json.dumps(config))
    write_manifest(path)
    with pytest.raises(IntegrityError, match=r"format 99 .* reads formats up to 1"):
        RewardEnsemble.load(path)


FRESH = """
import json, sys, torch
sys.path.insert(0, {repo!r})
from tests._envs import MovingSquareEnv
from torchrl.collectors import Collector
from torchrl.envs import TransformedEnv
from torchrl_pref import LearnedReward
torch.manual_seed(0)
env = TransformedEnv(MovingSquareEnv(size=36), LearnedReward.load({model!r}))
env.set_seed(3)
collector = Collector(env, None, frames_per_batch=40, total_frames=40)
batch = next(iter(collector))
collector.shutdown()
torch.save(batch.to_dict(), {out!r})
"""


def test_a_saved_reward_in_a_fresh_process_rewards_a_collector_as_relabel_does(tmp_path, ensemble):
    """A plain TorchRL collector (random policy) on an env wrapped with the saved reward,
    in another process: its rewards are those ``relabel`` writes for the same frames."""
    from pathlib import Path

    model = ensemble.save(tmp_path / "reward_model", stats=STATS)
    out = tmp_path / "batch.pt"
    repo = str(Path(__file__).resolve().parents[2])
    script = textwrap.dedent(FRESH.format(repo=repo, model=str(model), out=str(out)))
    done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True)
    assert done.returncode == 0, done.stderr[-2000:]
    batch = TensorDict(torch.load(out, weights_only=True), batch_size=[40])
    store = TrajectoryStore(64)
    store.extend(batch.select("pixels"))
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(64))
    rb.extend(TensorDict({("next", "reward"): torch.zeros(40, 1)}, [40]))
    relabel(rb, store, RewardEnsemble.load(model))
    relabelled = (rb[:]["next", "reward"] - STATS[0]) / STATS[1]
    torch.testing.assert_close(batch["next", "reward"], relabelled, rtol=0, atol=1e-6)


def test_a_saved_reward_carries_its_frame_recipe_and_refuses_another_frame(tmp_path):
    """Measured before: ``reward_model/`` recorded no frame convention, so a reward trained
    on the frame after the action loaded as ``before`` and scored other frames."""
    ensemble = RewardEnsemble((1, 36, 36), action_dim=1, num_members=2)
    ensemble.frame_recipe = {"frame": "after", "domain": "mountaincar", "size": 36}
    loaded = LearnedReward.load(ensemble.save(tmp_path / "reward_model"))
    assert loaded.frame == "after" and loaded.ensemble.frame_recipe["size"] == 36
    with pytest.raises(ValueError, match="trained on the frame 'after'"):
        LearnedReward.load(tmp_path / "reward_model", frame="before")
    ensemble.frame_recipe = {"frame": "sideways"}
    with pytest.raises(ValueError, match="frame_recipe's frame"):
        ensemble.save(tmp_path / "other")


def test_wrapping_an_env_checks_its_specs_against_the_reward():
    """The env's frames and action are checked when the transform is appended, naming what
    differs. Measured before: nothing was checked, and a missing frames entry was reported
    at the first step as 'got (1,)'."""
    wrong_size = RewardEnsemble((3, 48, 48), action_dim=2, num_members=1)
    wrong_size.frame_recipe = {"frame": "before", "size": 48}
    match = r"shape \(3, 36, 36\) \(the ensemble reads \(3, 48, 48\)\).*size=48"
    with pytest.raises(ValueError, match=match):
        _ = TransformedEnv(Square(), LearnedReward(wrong_size)).observation_spec
    with pytest.raises(ValueError, match="reads actions of size 3"):
        _ = TransformedEnv(Square(), LearnedReward(RewardEnsemble(FRAME, action_dim=3))).action_spec
    renamed = TransformedEnv(Square(), RenameTransform(["pixels"], ["frames"]))
    with pytest.raises(KeyError, match=r"reads 'pixels': the env's observations are \[.*frames"):
        renamed.append_transform(LearnedReward(RewardEnsemble(FRAME, action_dim=2)))
        _ = renamed.observation_spec
    ok = TransformedEnv(Square(), LearnedReward(RewardEnsemble(FRAME, action_dim=2, num_members=1)))
    assert ok.rollout(3)["next", "reward"].shape == (3, 1)
    steps = TensorDict(action=torch.zeros(2, 2), batch_size=[2])
    with pytest.raises(KeyError, match="reads 'pixels', which is not among"):
        LearnedReward(RewardEnsemble(FRAME, action_dim=2))(steps)
