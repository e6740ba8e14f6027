"""Tests of torchrl_pref.feedback.round: PEBBLE's round inside the package."""

from __future__ import annotations

import torch
from tensordict import TensorDict

from torchrl_pref import (
    KCenterSelector,
    PreferenceBuffer,
    PreferenceLoss,
    PreferenceRound,
    RewardEnsemble,
    RewardTrainer,
    SimulatedTeacher,
    TrajectoryStore,
    UniformSelector,
    pair_features,
)


def filled_store(steps: int = 600, episode: int = 100) -> TrajectoryStore:
    gen = torch.Generator().manual_seed(0)
    store = TrajectoryStore(capacity=steps)
    store.extend(
        TensorDict(
            pixels=torch.randint(0, 255, (steps, 1, 16, 16), generator=gen, dtype=torch.uint8),
            observation=torch.randn(steps, 2, generator=gen),
            true_reward=torch.randn(steps, generator=gen),
            is_init=torch.arange(steps) % episode == 0,
            batch_size=[steps],
        )
    )
    return store


def make_round(tmp_path, selector, teacher=None, first=None) -> PreferenceRound:
    torch.manual_seed(0)
    ensemble = RewardEnsemble(
        (1, 16, 16), num_members=2, encoder="drq", feature_dim=8, hidden_dim=8
    )
    trainer = RewardTrainer(
        PreferenceLoss(ensemble),
        torch.optim.Adam(ensemble.parameters(), lr=1e-3),
        batch_pairs=8,
        max_epochs=1,
    )
    return PreferenceRound(
        filled_store(),
        PreferenceBuffer(tmp_path / "prefs", capacity=64),
        teacher or SimulatedTeacher.from_preset("oracle"),
        trainer,
        selector=selector,
        first_selector=first or UniformSelector(seed=0),
        segment_length=10,
    )


class RecordingKCenter(KCenterSelector):
    def select(self, candidates, k, labelled=None):
        self.labelled = labelled
        return super().select(candidates, k, labelled)


def test_kcenter_gets_the_labelled_pairs_as_centres(tmp_path):
    selector = RecordingKCenter(large_batch=2)
    round_ = make_round(tmp_path, selector)
    first = round_(6)
    assert first.metrics["feedback/labelled"] == 6 and "reward/accuracy" in first.metrics
    round_(5)
    committed = pair_features(first.queries, ("segments", "observation"))
    assert torch.equal(selector.labelled["features"], committed)  # B-Pref's KCenterGreedy
    assert len(round_.buffer) == 11 and round_.rounds == 2


def test_skipped_queries_use_the_budget(tmp_path):
    teacher = SimulatedTeacher(eps_skip=1.0)  # skips every pair below the threshold
    round_ = make_round(tmp_path, UniformSelector(seed=1), teacher=teacher)
    teacher.prepare(mean_episode_return=1e6, segment_length=10, episode_length=100)
    round_.teacher.prepare = lambda *args: None  # keep the huge threshold
    result = round_(4)
    assert teacher.counts.asked == 4 and teacher.counts.skipped == 4
    assert len(round_.buffer) == 0 and "reward/accuracy" not in result.metrics
    assert not result.queries["answered"].any()


def test_answers_given_while_the_run_was_away_join_the_buffer_first(tmp_path):
    from torchrl_pref import HumanTeacher

    teacher = HumanTeacher(tmp_path / "human", serve=False, timeout_s=0.2, poll_s=0.05)
    round_ = make_round(tmp_path, UniformSelector(seed=2), teacher=teacher)
    pairs = round_.candidates(UniformSelector(seed=3), 2)
    teacher.publish(pairs)
    teacher.db.answer(0, "ada", "left")  # offline, after the run stopped
    result = round_(2)  # nobody answers this round: it times out
    assert result.recovered == 1
    assert len(round_.buffer) == 1 and round_.buffer[:]["label"].tolist() == [0.0]
    assert round_.recover() == 0  # moved once
    teacher.close()


def test_state_dict_restores_rounds_and_generators(tmp_path):
    round_ = make_round(tmp_path, KCenterSelector(large_batch=2))
    round_(4)
    state = round_.state_dict()
    again = make_round(tmp_path / "other", KCenterSelector(large_batch=2))
    again.load_state_dict(state)
    assert again.rounds == 1
    assert torch.equal(
        again.first_selector.generator.get_state(), state["first_selector_generator"]
    )
