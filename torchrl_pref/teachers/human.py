"""A teacher who is a person: queries published to a browser page, answers read from SQLite."""

from __future__ import annotations

import logging
import time
from collections.abc import Iterator
from pathlib import Path

import torch
from tensordict import TensorDictBase

from torchrl_pref.data.integrity import IntegrityError, refuse_symlinks
from torchrl_pref.labelling.clips import QueryArchive
from torchrl_pref.labelling.db import LabelDB
from torchrl_pref.labelling.server import LabelServer
from torchrl_pref.teachers.base import FeedbackCounts, Teacher

_log = logging.getLogger(__name__)


class HumanTeacher(Teacher):
    """Shows each round of queries on a local web page and waits for people's answers.

    ``label(pairs)`` saves the pairs (frames included) under ``root/queries``,
    publishes them in ``root/labels.sqlite``, prints the page's URL and waits until
    every query holds ``answers_per_query`` answers or ``timeout_s`` passes; then
    the round is closed and the answers it got are returned (left = 0, right = 1,
    equal = 0.5, the mean when several people answered; unanswered and skipped
    queries are masked out). Answers live in SQLite from the moment the page says
    "saved"; ``recover()`` hands back those that never reached the preference buffer.

    Args:
        root: directory of the database, the saved queries and their clips.
        timeout_s: longest wait for a round's answers.
        answers_per_query: people who answer each query.
        host: address the page is served on (see ``LabelServer``).
        port: its port; 0 picks a free one (``url`` tells which).
        token: the token every request must carry; None draws one (printed in
            ``url``), "" serves without one on localhost only (see ``LabelServer``).
        serve: False serves nothing: answers come from a page served by another
            process (``python -m torchrl_pref.labelling serve``).
        poll_s: how often the database is read while waiting.
        segment_id_key: per-step ids under ``segments`` whose first entry names a
            segment in the exported answers.

    Examples:
        >>> import tempfile, threading, torch
        >>> from tensordict import TensorDict
        >>> teacher = HumanTeacher(tempfile.mkdtemp(), timeout_s=5, serve=False)
        >>> pairs = TensorDict(
        ...     {("segments", "pixels"): torch.zeros(2, 2, 3, 1, 16, 16, dtype=torch.uint8)}, [2]
        ... )
        >>> def person():  # answers through the database, as the page does
        ...     while (q := teacher.db.next_query("ada")) is None:
        ...         time.sleep(0.01)
        ...     teacher.db.answer(q.id, "ada", "right")
        ...     teacher.db.answer(teacher.db.next_query("ada").id, "ada", "skip")
        >>> threading.Thread(target=person).start()
        >>> labels, mask = teacher.label(pairs)  # logs where the queries wait (INFO)
        >>> labels.tolist(), mask.tolist()
        ([1.0, 0.0], [True, False])
    """

    def __init__(
        self,
        root: str | Path,
        timeout_s: float = 600.0,
        answers_per_query: int = 1,
        host: str = "127.0.0.1",
        port: int = 8765,
        token: str | None = None,
        serve: bool = True,
        poll_s: float = 0.25,
        segment_id_key: str = "step_id",
    ) -> None:
        if timeout_s <= 0:
            raise ValueError(f"timeout_s must be > 0, got {timeout_s}.")
        if answers_per_query < 1:
            raise ValueError(f"answers_per_query must be >= 1, got {answers_per_query}.")
        self.root = Path(root)
        if self.root.is_symlink():
            raise IntegrityError(
                f"{self.root} is a symbolic link: the labelling writes only in a directory of "
                "its own."
            )
        self.archive = QueryArchive(refuse_symlinks(self.root / "queries", self.root))
        database = self.root / "labels.sqlite"
        if LabelDB.is_new(database) and self.archive.rounds():  # missing, or emptied
            raise IntegrityError(
                f"{database} is missing or empty but {self.archive.root} holds published rounds: "
                "their answers would be asked for again. Restore the file, or start the run "
                "in a new directory."
            )
        self.db = LabelDB(database)
        try:
            self._refuse_lost_rounds(self.db.next_round())
        except IntegrityError:
            self.db.close()
            raise
        self.timeout_s, self.answers_per_query, self.poll_s = timeout_s, answers_per_query, poll_s
        self.segment_id_key = segment_id_key
        self.counts = FeedbackCounts()
        self.server = (
            LabelServer(self.db, self.archive, host, port, token).start() if serve else None
        )
        self._last: tuple[int, list[int]] | None = None

    def _refuse_lost_rounds(self, next_round: int) -> None:
        """A round file past the database's next round means the database lost rounds (an
        older copy restored): publishing would overwrite frames its answers name. (The
        next round's own file may be there: saved, then the run was killed before it was
        published; it is written again.)"""
        later = [r for r in self.archive.rounds() if r > next_round]
        if later:
            raise IntegrityError(
                f"{self.db.path} has published {next_round} round(s) but "
                f"{self.archive.root} holds round_{later[-1]:05d}.pt: the database is older "
                "than its queries; restore the newer one, or start the run in a new directory."
            )

    @property
    def url(self) -> str | None:
        return self.server.url if self.server is not None else None

    def set_status(self, message: str) -> None:
        """What the page shows while no query is waiting."""
        self.db.set_info("status", message)

    def set_budget(self, used: int, total: int) -> None:
        self.db.set_info("budget", f"{used} / {total}")

    def _segment_ids(self, pairs: TensorDictBase) -> list[tuple[int, int]]:
        ids = pairs.get(("segments", self.segment_id_key), None)
        if ids is None:
            return [(-1, -1)] * pairs.batch_size[0]
        first = ids.reshape(*ids.shape[:3])[:, :, 0]
        return [tuple(pair) for pair in first.tolist()]

    def _labels(self, round_index: int, positions: list[int], answers=None):
        answers = self.db.round_labels(round_index) if answers is None else answers
        labels = torch.zeros(len(positions))
        mask = torch.zeros(len(positions), dtype=torch.bool)
        for i, position in enumerate(positions):
            given = answers.get(position, [])
            if given:
                labels[i], mask[i] = sum(given) / len(given), True
        return labels, mask

    def publish(self, pairs: TensorDictBase) -> int:
        """Save and publish a round of queries without waiting; returns the round's index."""
        segments = pairs.get("segments", None)
        if segments is None or "pixels" not in segments.keys():  # noqa: SIM118 (TensorDict)
            raise KeyError("pairs need ('segments', 'pixels') [B, 2, T, C, H, W] to be shown.")
        n, length = pairs.batch_size[0], segments.batch_size[-1]
        round_index = self.db.next_round()
        self._refuse_lost_rounds(round_index)
        # the frames are on disk before any labeller can be shown the query
        self.archive.save_round(round_index, pairs.select("segments"))
        self.db.publish(round_index, self._segment_ids(pairs), length, self.answers_per_query)
        self.set_status(f"round {round_index}: {n} queries are waiting for your answers")
        return round_index

    def label(self, pairs: TensorDictBase) -> tuple[torch.Tensor, torch.Tensor]:
        round_index = self.publish(pairs)
        n = pairs.batch_size[0]
        where = self.url or f"the page serving {self.root}"
        _log.info(
            "round %d: %d queries waiting at %s (the run waits up to %g s)",
            round_index,
            n,
            where,
            self.timeout_s,
        )
        deadline = time.monotonic() + self.timeout_s
        while not self.db.round_done(round_index) and time.monotonic() < deadline:
            time.sleep(self.poll_s)
        self.db.close_round(round_index)
        positions = list(range(n))
        labels, mask = self._labels(round_index, positions)
        if not self.db.round_done(round_index):
            _log.warning(
                "round %d timed out after %g s: going on with the %d of %d queries answered",
                round_index,
                self.timeout_s,
                int(mask.sum()),
                n,
            )
        self.counts.add(
            asked=n, labelled=int(mask.sum()), equal=int(((labels == 0.5) & mask).sum())
        )
        self.set_status("the run is training on your answers; new queries will appear here")
        self._last = (round_index, [p for p in positions if mask[p]])
        return labels, mask

    def committed(self, slots: torch.Tensor) -> None:
        if self._last is None:
            return
        round_index, positions = self._last
        if len(positions) != len(slots):
            raise ValueError(
                f"{len(slots)} buffer slots for the {len(positions)} answered queries of "
                f"round {round_index}."
            )
        self.db.mark_committed(round_index, positions, slots.tolist())
        self._last = None

    def recover(self) -> TensorDictBase | None:
        """The first round holding answered queries not in the buffer, with labels."""
        for round_index in self.db.uncommitted_rounds():
            done = self.db.committed_positions(round_index)
            answers = self.db.round_labels(round_index)
            positions = sorted(p for p, given in answers.items() if given and p not in done)
            if not positions:
                continue
            pairs = self.archive.load_round(round_index)[torch.tensor(positions)]
            pairs["label"], _ = self._labels(round_index, positions, answers)
            self._last = (round_index, positions)
            return pairs
        return None

    def recount(self) -> FeedbackCounts:
        """The counts as the database holds them: every query published (in any run of
        this directory) asked, every one with an answer other than a skip labelled."""
        counts = FeedbackCounts()
        for round_index in range(self.db.next_round()):
            answers = self.db.round_labels(round_index)
            labels = [sum(given) / len(given) for given in answers.values() if given]
            counts.add(asked=len(answers), labelled=len(labels), equal=labels.count(0.5))
        self.counts = counts
        return counts

    def load_state_dict(self, state: dict) -> None:
        # the database, committed answer by answer, is newer than any checkpoint: what it
        # published counts towards the budget, whatever the checkpoint's counters say
        super().load_state_dict(state)
        self.recount()

    def resumed(self) -> bool:
        """A resumed run: the rounds the killed one left open are closed (their wait ended
        with it; the answers they got stay, for :meth:`recover`) and the counts re-read."""
        for round_index in range(self.db.next_round()):
            self.db.close_round(round_index)
        self._last = None
        self.recount()
        return True

    def asked_pairs(self) -> Iterator[TensorDictBase]:
        """Every published round's pairs (the page showed them: never to be asked again)."""
        published = self.db.next_round()
        for round_index in self.archive.rounds():
            if round_index < published:  # a round saved but never published is redone
                yield self.archive.load_round(round_index)

    def close(self) -> None:
        if self.server is not None:
            self.server.stop()
        self.db.close()
