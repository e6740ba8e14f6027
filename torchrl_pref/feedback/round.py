"""PreferenceRound: PEBBLE's feedback round, select -> ask -> commit -> train, in one call."""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey

from torchrl_pref.data.integrity import pair_checksums
from torchrl_pref.data.preference_buffer import PreferenceBuffer
from torchrl_pref.data.trajectory_store import TrajectoryStore
from torchrl_pref.feedback.queries import QuerySelector, member_preference_probs, pair_features
from torchrl_pref.feedback.reward_trainer import RewardTrainer
from torchrl_pref.teachers.base import Teacher

_log = logging.getLogger(__name__)


def pair_ids(pairs: TensorDictBase, segments_key: NestedKey = "segments") -> list[int]:
    """Each pair's identity: the CRC-32 of its segments (every entry, frames included, in
    sorted key order), equal for pairs whose segments are the same byte for byte.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> frames = torch.arange(3).view(3, 1, 1, 1).expand(3, 2, 4, 5).to(torch.uint8)
        >>> pairs = TensorDict(segments=TensorDict(pixels=frames, batch_size=[3, 2, 4]),
        ...                    label=torch.tensor([0.0, 1.0, 0.5]), batch_size=[3])
        >>> ids = pair_ids(pairs)
        >>> ids[0] == pair_ids(pairs[:1].exclude("label"))[0], len(set(ids))
        (True, 3)
    """
    return pair_checksums(pairs.select(segments_key))


@dataclass
class RoundResult:
    """What a round did.

    Attributes:
        queries: the pairs shown ``[k]`` with their ``label`` and ``answered`` mask.
        metrics: ``feedback/*`` counts and, when the reward was trained, ``reward/*``
            and ``time/reward_train``.
        recovered: answers given while the run was away, moved into the buffer first.

    Examples:
        >>> from tensordict import TensorDict
        >>> result = RoundResult(TensorDict(batch_size=[0]), {"feedback/asked": 0})
        >>> result.metrics["feedback/asked"], result.recovered
        (0, 0)
    """

    queries: TensorDictBase
    metrics: dict[str, float] = field(default_factory=dict)
    recovered: int = 0


class PreferenceRound:
    """One PEBBLE feedback round, callable from any loop that fills a trajectory store.

    Each call:

    1. moves answers the teacher holds but the buffer lacks into the buffer
       (``teacher.recover()``: a run killed while a round was open, offline labels);
    2. draws ``selector.num_candidates(k)`` candidate pairs of ``segment_length``
       steps from the store and keeps ``k`` with the selector (``first_selector`` in
       the first round, PEBBLE's uniform one); k-center selectors get the labelled
       pairs' features as existing centres, as B-Pref's ``KCenterGreedy`` does;
    3. asks the teacher (``teacher.prepare`` first rescales a simulated teacher's
       skip/equal thresholds when ``mean_episode_return`` is given);
    4. commits the answered pairs to the preference buffer and tells the teacher
       where they went (``teacher.committed``);
    5. trains the reward ensemble on the whole buffer (:class:`RewardTrainer`).

    No pair is asked twice: candidates whose segments (:func:`pair_ids`) are those of a
    pair in the preference buffer, of one the teacher was shown
    (``teacher.asked_pairs()``, read at the first round) or of one this round object
    asked are drawn again. A resumed run replays the random streams of its checkpoint,
    so without this it would draw the pairs labelled after the checkpoint once more.

    Args:
        store: the trajectory store the segments are drawn from.
        buffer: the persistent preference buffer.
        teacher: who labels.
        trainer: trains the reward ensemble (its loss holds the ensemble).
        selector: picks the queries of rounds after the first.
        first_selector: picks the first round's (default: ``selector``).
        segment_length: steps per segment (PEBBLE: 50).
        features_key: what k-center selectors compare, inside each pair (B-Pref: the
            states of both segments).

    Examples:
        >>> import tempfile, torch
        >>> from tensordict import TensorDict
        >>> from torchrl_pref import (PreferenceBuffer, PreferenceLoss, PreferenceRound,
        ...     RewardEnsemble, RewardTrainer, SimulatedTeacher, TrajectoryStore, make_selector)
        >>> store = TrajectoryStore(capacity=500)
        >>> store.extend(TensorDict(
        ...     pixels=torch.randint(0, 255, (400, 1, 36, 36), dtype=torch.uint8),
        ...     observation=torch.randn(400, 2), true_reward=torch.randn(400),
        ...     is_init=(torch.arange(400) % 100 == 0), batch_size=[400]))
        >>> ensemble = RewardEnsemble((1, 36, 36), num_members=3)
        >>> trainer = RewardTrainer(PreferenceLoss(ensemble),
        ...     torch.optim.Adam(ensemble.parameters(), lr=3e-4), batch_pairs=8, max_epochs=2)
        >>> round_ = PreferenceRound(store, PreferenceBuffer(tempfile.mkdtemp(), capacity=64),
        ...     SimulatedTeacher.from_preset("oracle"), trainer,
        ...     selector=make_selector("kcenter_disagreement", large_batch=2),
        ...     first_selector=make_selector("uniform", seed=0), segment_length=10)
        >>> result = round_(8)
        >>> result.queries.batch_size, result.metrics["feedback/labelled"]
        (torch.Size([8]), 8)
        >>> len(round_(8).queries), len(round_.buffer)
        (8, 16)
    """

    def __init__(
        self,
        store: TrajectoryStore,
        buffer: PreferenceBuffer,
        teacher: Teacher,
        trainer: RewardTrainer,
        selector: QuerySelector,
        first_selector: QuerySelector | None = None,
        segment_length: int = 50,
        features_key: NestedKey = ("segments", "observation"),
    ) -> None:
        if segment_length < 1:
            raise ValueError(f"segment_length must be >= 1, got {segment_length}.")
        self.store, self.buffer, self.teacher, self.trainer = store, buffer, teacher, trainer
        self.selector = selector
        self.first_selector = first_selector if first_selector is not None else selector
        self.segment_length = segment_length
        self.features_key = features_key
        self.rounds = 0
        self._restored_end: int | None = None  # the buffer's appends when the state was saved
        self._restored_asked: int | None = None  # the teacher's asked count then
        self._asked: set[int] | None = None  # pair_ids never to be asked (None: not read yet)
        #: draws of candidates, at most, to find pairs never asked (then fewer are asked)
        self.max_draws = 10

    @property
    def ensemble(self):
        return self.trainer.loss.reward_model.ensemble

    def recover(self) -> int:
        """Move the answers the teacher holds but the buffer lacks; how many moved."""
        moved = 0
        while (pairs := self.teacher.recover()) is not None:
            slots = self._committed_already(pairs)
            new = slots < 0
            if new.any():
                slots[new] = self.buffer.extend(pairs[new])
            self.teacher.committed(slots)
            self._remember(pairs)
            moved += int(new.sum())
        return moved

    def _committed_already(self, pairs: TensorDictBase) -> torch.Tensor:
        """The append numbers of ``pairs`` the buffer's newest entries already hold, -1 for
        the others: a run killed between a commit and the teacher's record of it left
        them there (the next append is always after the recovery, so they are the newest).
        """
        n = pairs.batch_size[0]
        slots = torch.full((n,), -1, dtype=torch.long)
        state = self.buffer.state()
        window = min(state["size"], n)
        if window == 0:
            return slots
        newest = self.buffer[state["size"] - window :]
        if set(newest.keys(True, True)) != set(pairs.keys(True, True)):
            return slots  # another layout: the append refuses them with its own error
        appended = range(state["end"] - window, state["end"])
        held = dict(zip(pair_checksums(newest), appended, strict=True))
        for i, crc in enumerate(pair_checksums(pairs)):
            slots[i] = held.pop(crc, -1)
        return slots

    def _asked_ids(self) -> set[int]:
        """The pairs never to be asked: the buffer's, the teacher's shown ones, this
        object's (read from disk once, at the first round)."""
        if self._asked is None:
            asked: set[int] = set()
            size = len(self.buffer)
            for first in range(0, size, 256):  # bounded memory for large buffers
                asked.update(pair_ids(self.buffer[first : first + 256]))
            for pairs in self.teacher.asked_pairs():
                asked.update(pair_ids(pairs))
            self._asked = asked
        return self._asked

    def _remember(self, pairs: TensorDictBase) -> None:
        if self._asked is not None and "segments" in pairs.keys():  # noqa: SIM118 (TensorDict)
            self._asked.update(pair_ids(pairs))

    def _fresh_pairs(self, n: int) -> TensorDictBase:
        """``n`` pairs from the store (fewer if ``max_draws`` draws found no more), none of
        them asked before and no two the same."""
        asked, seen = self._asked_ids(), set()
        parts: list[TensorDictBase] = []
        found = 0
        for _ in range(self.max_draws):
            drawn = self.store.sample_pairs(n - found, self.segment_length)
            keep = []
            for i, crc in enumerate(pair_ids(drawn)):
                if crc not in asked and crc not in seen:
                    seen.add(crc)
                    keep.append(i)
            if len(keep) == drawn.batch_size[0] and not parts:
                return drawn  # the usual case: the draw as it came
            parts.append(drawn[torch.tensor(keep, dtype=torch.long)])
            found += len(keep)
            if found == n:
                break
        if found < n:
            _log.warning(
                "%d of %d candidate pairs found after %d draws: the others had been asked",
                found,
                n,
                self.max_draws,
            )
        # tensordict overrides torch.cat for TensorDicts; torch's stubs only know tensors
        return torch.cat(parts)  # type: ignore[arg-type, return-value]

    def candidates(self, selector: QuerySelector, k: int) -> TensorDictBase:
        """Candidate pairs ``[N]`` with what ``selector`` reads, none of them asked before."""
        n = selector.num_candidates(k)
        candidates = self._fresh_pairs(n)
        if selector.reads_probs:
            candidates[selector.probs_key] = member_preference_probs(self.ensemble, candidates)
        if selector.reads_features:
            candidates[selector.features_key] = pair_features(candidates, self.features_key)
        return candidates

    def labelled(self, selector: QuerySelector) -> TensorDictBase | None:
        """The labelled pairs' k-center features, the centres new queries keep away from."""
        if not selector.reads_features or len(self.buffer) == 0:
            return None
        features = self.buffer.entry(self.features_key).reshape(len(self.buffer), -1).float()
        return TensorDict({selector.features_key: features}, batch_size=[len(self.buffer)])

    def __call__(
        self,
        num_queries: int,
        mean_episode_return: float | None = None,
        episode_length: int | None = None,
        train: bool = True,
    ) -> RoundResult:
        """Run a round of ``num_queries`` queries; see the class docstring.

        Args:
            num_queries: queries to ask (the budget left is the caller's to count).
            mean_episode_return: recent mean true return, for simulated teachers'
                thresholds (with ``episode_length``).
            episode_length: steps of a full episode.
            train: train the reward on the buffer after committing.
        """
        if num_queries < 1:
            raise ValueError(f"num_queries must be >= 1, got {num_queries}.")
        recovered = self.recover()
        selector = self.first_selector if self.rounds == 0 else self.selector
        candidates = self.candidates(selector, num_queries)
        if candidates.batch_size[0] == 0:  # every pair the store can give was asked
            metrics: dict[str, float] = {
                f"feedback/{k}": v for k, v in self.teacher.counts.as_dict().items()
            }
            return RoundResult(queries=candidates, metrics=metrics, recovered=recovered)
        chosen = selector.select(candidates, num_queries, self.labelled(selector))
        queries = candidates[chosen].exclude(selector.probs_key, selector.features_key)
        if mean_episode_return is not None:
            self.teacher.prepare(mean_episode_return, self.segment_length, episode_length)
        labels, answered = self.teacher.label(queries)
        self._remember(queries)  # asked: answered or not, never again
        queries["label"], queries["answered"] = labels, answered
        slots = self.buffer.extend(queries[answered].exclude("answered"))
        self.teacher.committed(slots)
        metrics = {f"feedback/{name}": v for name, v in self.teacher.counts.as_dict().items()}
        if train and len(self.buffer):
            metrics.update(self.trainer.train(self.buffer))
        self.rounds += 1
        return RoundResult(queries=queries, metrics=metrics, recovered=recovered)

    def catch_up(self) -> int:
        """Count the labels committed after the state this round was restored from, and
        move the answers the teacher holds but the buffer lacks.

        A run killed between a round's commit and the next checkpoint resumes from the
        older checkpoint, while the preference buffer (committed label by label) holds
        the newer labels. They are counted as asked and labelled, and as a round, so the
        budget is what the buffer says and no query is asked twice (nor a committed label
        evicted by a repeated round). A teacher with records of its own (a human
        teacher's database: every query it published, every answer) closes the rounds
        the killed run left open and counts from those records instead
        (``teacher.resumed()``); the answers they hold join the buffer now (:meth:`recover`).
        Call once after :meth:`load_state_dict`.

        Returns:
            How many labels the buffer holds beyond the restored state, those recovered
            now included (0 if none).
        """
        restored, self._restored_end = self._restored_end, None
        asked, self._restored_asked = self._restored_asked, None
        own_counts = self.teacher.resumed()
        extra = 0 if restored is None else max(0, self.buffer.state()["end"] - restored)
        if extra and not own_counts:
            newest = self.buffer.entry("label")[-min(extra, len(self.buffer)) :]
            self.teacher.counts.add(asked=extra, labelled=extra, equal=int((newest == 0.5).sum()))
        moved = self.recover()
        published = asked is not None and self.teacher.counts.asked > asked
        if extra or moved or published:
            self.rounds += 1
        return extra + moved

    def state_dict(self) -> dict:
        state = {
            "rounds": self.rounds,
            "trainer": self.trainer.state_dict(),
            "buffer_end": self.buffer.state()["end"],
            "asked": self.teacher.counts.asked,
        }
        for name in ("first_selector", "selector"):
            generator = getattr(getattr(self, name), "generator", None)
            if generator is not None:
                state[f"{name}_generator"] = generator.get_state()
        return state

    def load_state_dict(self, state: dict) -> None:
        self.rounds = state["rounds"]
        self._restored_end = state.get("buffer_end")  # absent in checkpoints before it
        self._restored_asked = state.get("asked")
        self._asked = None  # read again from the buffer and the teacher
        self.trainer.load_state_dict(state["trainer"])
        for name in ("first_selector", "selector"):
            if f"{name}_generator" in state:
                getattr(self, name).generator.set_state(state[f"{name}_generator"])
