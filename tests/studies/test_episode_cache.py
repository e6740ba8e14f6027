"""EpisodeCache: episodes written once, read back memory-mapped, whole or not at all."""

from __future__ import annotations

import json
import os
import signal
import time

import pytest
import torch
from tensordict import TensorDict

from tests import _processes as processes
from tests import _writers as writers
from tests._synthetic import numbered_episode
from torchrl_pref.data.integrity import IntegrityError
from torchrl_pref.envs import make_env
from torchrl_pref.studies import EpisodeCache, episode_record


def test_episodes_come_back_bit_for_bit_memory_mapped(tmp_path):
    cache = EpisodeCache(tmp_path, {"domain": "toy"})
    for i in range(3):
        cache.append(numbered_episode(i), behaviour=f"b{i}")
    reopened = EpisodeCache(tmp_path, {"domain": "toy"})
    assert len(reopened) == 3
    for i, episode in enumerate(reopened.episodes()):
        assert (episode == numbered_episode(i)).all()
        assert type(episode["pixels"]).__name__ == "MemoryMappedTensor"
    info = reopened.infos[1]
    assert info["behaviour"] == "b1" and info["steps"] == 6 and info["goal"] is True
    assert info["return"] == pytest.approx(numbered_episode(1)["true_reward"].sum().item())
    assert reopened.returns(["b0", "b2"]) == [
        reopened.infos[0]["return"],
        reopened.infos[2]["return"],
    ]


def test_fill_collects_only_the_missing_episodes(tmp_path):
    calls = []

    def rollout(index):
        calls.append(index)
        return numbered_episode(index)

    EpisodeCache(tmp_path).fill(2, rollout, lambda i: "random", log=None)
    EpisodeCache(tmp_path).fill(5, rollout, lambda i: "random", log=None)
    assert calls == [0, 1, 2, 3, 4]
    assert len(EpisodeCache(tmp_path)) == 5


def test_another_config_is_refused_naming_the_key(tmp_path):
    EpisodeCache(tmp_path, {"domain": "sweep_into", "size": 48, "episodes": 40})
    with pytest.raises(ValueError, match=r"size: 48 \(on disk\) != 84"):
        EpisodeCache(tmp_path, {"domain": "sweep_into", "size": 84, "episodes": 40})


def test_bad_episodes_are_refused_and_change_nothing(tmp_path):
    cache = EpisodeCache(tmp_path)
    with pytest.raises(KeyError, match="true_reward"):
        cache.append(TensorDict(pixels=torch.zeros(3, 1, 2, 2), batch_size=[3]), "x")
    with pytest.raises(ValueError, match=r"TensorDict \[T\] with T > 0"):
        cache.append(TensorDict(true_reward=torch.zeros(0), batch_size=[0]), "x")
    with pytest.raises(ValueError, match=r"TensorDict \[T\]"):
        cache.append(TensorDict(true_reward=torch.zeros(2, 3), batch_size=[2, 3]), "x")
    assert len(EpisodeCache(tmp_path)) == 0 and sorted(p.name for p in tmp_path.iterdir()) == [
        "config.json"
    ]


def test_a_gap_in_the_numbering_is_named(tmp_path):
    cache = EpisodeCache(tmp_path)
    for i in range(3):
        cache.append(numbered_episode(i), "b")
    (tmp_path / "000001").rename(tmp_path / "000007")
    with pytest.raises(ValueError, match="has a gap"):
        EpisodeCache(tmp_path)


def test_sigkill_while_filling_keeps_whole_episodes_and_resumes(tmp_path):
    generator = torch.Generator().manual_seed(0)
    sizes = []
    for _ in range(5):
        before = len(EpisodeCache(tmp_path / "c"))
        proc = processes.start(writers.fill_episode_cache, str(tmp_path / "c"))
        deadline = time.time() + 60
        while len(list((tmp_path / "c").glob("0*"))) < before + 2 and time.time() < deadline:
            time.sleep(0.01)
        time.sleep(0.3 * torch.rand((), generator=generator).item())
        os.kill(proc.pid, signal.SIGKILL)
        proc.join()
        cache = EpisodeCache(tmp_path / "c")  # removes a half-written episode
        assert len(cache) > before
        sizes.append(len(cache))
        for i in range(len(cache)):
            assert (cache[i] == numbered_episode(i)).all(), f"episode {i} differs after a kill"
            assert cache.infos[i]["behaviour"] == f"b{i}"
        assert not list((tmp_path / "c").glob(".partial-*"))
    assert sizes == sorted(sizes)


def test_episode_record_of_a_real_rollout_holds_what_the_study_reads():
    env = make_env("mountaincar", seed=0, size=16, grayscale=True)
    rollout = env.rollout(30)
    record = episode_record(rollout)
    env.close()
    assert torch.equal(record["pixels"], rollout["next", "pixels"])
    assert torch.equal(record["true_reward"], rollout["next", "reward"].reshape(-1))
    assert record["is_init"].sum() == 1 and record["is_init"][0]
    assert record["goal"].dtype == torch.bool and not record["goal"].any()
    assert json.dumps(record["true_reward"].tolist())  # plain floats


def test_a_link_planted_at_the_config_s_temporary_file_is_never_written_through(tmp_path):
    """Measured before: a new cache wrote its config through a link at ``config.json.tmp``
    (a file created outside), then moved the link into place as its config."""
    outside = tmp_path / "outside"
    outside.mkdir()
    (tmp_path / "cache").mkdir()
    (tmp_path / "cache" / "config.json.tmp").symlink_to(outside / "config.json")
    with pytest.raises(IntegrityError, match=r"config\.json\.tmp is a symbolic link"):
        EpisodeCache(tmp_path / "cache", {"domain": "toy"})
    assert list(outside.iterdir()) == []
    assert not (tmp_path / "cache" / "config.json").exists()
