"""Tests of torchrl_pref.feedback.round: PEBBLE's round inside the package."""

from __future__ import annotations

import threading
import time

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
)
from torchrl_pref.feedback import pair_features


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


def pair_ids(pairs):
    """Each pair's segments, byte for byte, as a CRC-32."""
    from torchrl_pref.data.integrity import pair_checksums

    return pair_checksums(pairs.select("segments"))


def test_a_resumed_round_never_asks_a_labelled_pair_again(tmp_path):
    """Killed between a round's commit and the next checkpoint: the resumed run replays the
    checkpoint's random streams (store draws, the selector's generator), so it drew the
    same candidates and asked the committed pairs again (measured before: all 4 repeated)."""
    round_ = make_round(tmp_path, UniformSelector(seed=1))
    round_(4)
    state, rng = round_.state_dict(), torch.get_rng_state()  # the last checkpoint
    teacher_state = round_.teacher.state_dict()
    lost = round_(4).queries  # committed, then the kill, before the next checkpoint
    again = make_round(tmp_path, UniformSelector(seed=1))  # the resumed run, same buffer
    again.load_state_dict(state)
    again.teacher.load_state_dict(teacher_state)
    torch.set_rng_state(rng)
    assert again.catch_up() == 4 and again.teacher.counts.asked == 8
    asked = again(4).queries
    assert not set(pair_ids(asked)) & set(pair_ids(lost))  # none of them asked again
    labelled = pair_ids(again.buffer[:])
    assert len(labelled) == len(set(labelled)) == 12  # every pair in the buffer once


def answering(teacher, choices, who="ada"):
    """A person answering the next ``len(choices)`` queries through the database."""

    def person():
        for choice in choices:
            while (q := teacher.db.next_query(who)) is None:
                time.sleep(0.01)
            teacher.db.answer(q.id, who, choice)

    thread = threading.Thread(target=person, daemon=True)
    thread.start()
    return thread


def human(tmp_path, timeout_s=20.0):
    from torchrl_pref import HumanTeacher

    return HumanTeacher(tmp_path / "human", serve=False, timeout_s=timeout_s, poll_s=0.02)


def test_a_resumed_human_round_counts_every_published_query_and_loses_no_answer(tmp_path):
    """Killed while a round waited for a person: its queries were published and partly
    answered after the checkpoint. Measured before: the resumed budget ignored them (48
    queries published for a budget of 40 in the recipe's kill battery, 6-8 committed
    answers evicted) and the round stayed open."""
    teacher = human(tmp_path)
    round_ = make_round(tmp_path, UniformSelector(seed=1), teacher=teacher)
    answering(teacher, ["left", "skip", "right"])
    round_(3)
    state, teacher_state = round_.state_dict(), teacher.state_dict()  # the checkpoint
    teacher.publish(round_.candidates(round_.selector, 4))  # the next round's wait...
    answering(teacher, ["equal"]).join()
    teacher.close()  # ...ended by the kill: no close, no commit
    resumed = human(tmp_path)
    again = make_round(tmp_path, UniformSelector(seed=1), teacher=resumed)
    again.load_state_dict(state)
    resumed.load_state_dict(teacher_state)
    assert resumed.counts.asked == 7  # every published query, whatever the checkpoint says
    assert again.catch_up() == 1  # the answer given before the kill joined the buffer
    assert resumed.counts.as_dict() == {"asked": 7, "labelled": 3, "equal": 1, "skipped": 4}
    assert len(again.buffer) == 3 and again.buffer[:]["label"].tolist() == [0.0, 1.0, 0.5]
    assert resumed.db.next_query("ada") is None  # the killed run's round is closed
    assert resumed.recover() is None and again.rounds == 2
    resumed.close()


def test_answers_committed_before_a_kill_recorded_them_join_the_buffer_once(tmp_path):
    """Killed between the buffer's append and the database's record of it: the answers were
    in the buffer but not linked, and the resumed run appended them again."""
    teacher = human(tmp_path)
    round_ = make_round(tmp_path, UniformSelector(seed=1), teacher=teacher)
    state, teacher_state = round_.state_dict(), teacher.state_dict()
    queries = round_.candidates(round_.first_selector, 3)
    queries = queries.exclude(round_.first_selector.probs_key, round_.first_selector.features_key)
    answering(teacher, ["left", "right", "skip"])
    labels, answered = teacher.label(queries)
    queries["label"] = labels
    round_.buffer.extend(queries[answered])  # committed; killed before teacher.committed
    teacher.close()
    resumed = human(tmp_path)
    again = make_round(tmp_path, UniformSelector(seed=1), teacher=resumed)
    again.load_state_dict(state)
    resumed.load_state_dict(teacher_state)
    again.catch_up()
    assert again.recover() == 0 and resumed.recover() is None  # linked, not appended
    assert len(again.buffer) == 2 and resumed.db.committed_positions(0) == {0, 1}
    assert resumed.counts.labelled == len(again.buffer) == 2
    resumed.close()


def test_a_resumed_human_round_never_asks_a_published_pair_again(tmp_path):
    """A round nobody answered, then the kill: the resumed run replayed the same draws and
    published the same pairs again."""
    teacher = human(tmp_path, timeout_s=0.2)
    round_ = make_round(tmp_path, UniformSelector(seed=1), teacher=teacher)
    state, teacher_state, rng = round_.state_dict(), teacher.state_dict(), torch.get_rng_state()
    shown = round_(4).queries  # all unanswered: skipped, but published
    teacher.close()
    resumed = human(tmp_path, timeout_s=0.2)
    again = make_round(tmp_path, UniformSelector(seed=1), teacher=resumed)
    again.load_state_dict(state)
    resumed.load_state_dict(teacher_state)
    torch.set_rng_state(rng)
    again.catch_up()
    assert resumed.counts.asked == 4
    asked = again(4).queries
    assert not set(pair_ids(asked)) & set(pair_ids(shown))
    resumed.close()
