"""The teacher interface: ``label(pairs) -> (labels, mask)``."""

from __future__ import annotations

import abc
from collections.abc import Iterator
from dataclasses import asdict, dataclass

import torch
from tensordict import TensorDictBase


@dataclass
class FeedbackCounts:
    """What a teacher was asked and what it answered.

    ``asked`` counts every query shown, ``labelled`` those answered (equal
    included), ``skipped`` those left unanswered, ``equal`` the 0.5 answers.

    Examples:
        >>> counts = FeedbackCounts()
        >>> counts.add(asked=10, labelled=8, equal=3)
        >>> counts.skipped, counts.as_dict()["labelled"]
        (2, 8)
    """

    asked: int = 0
    labelled: int = 0
    equal: int = 0

    @property
    def skipped(self) -> int:
        return self.asked - self.labelled

    def add(self, asked: int, labelled: int, equal: int = 0) -> None:
        self.asked += asked
        self.labelled += labelled
        self.equal += equal

    def as_dict(self) -> dict[str, int]:
        return {**asdict(self), "skipped": self.skipped}


class Teacher(abc.ABC):
    """Answers preference queries.

    A teacher receives a batch ``[B]`` of pairs (two segments under
    ``segments``, batch ``[B, 2, T]``) and returns ``labels [B]`` in ``[0, 1]``
    (the probability that segment 1 is preferred, 0.5 for equal) and
    ``mask [B]`` (False where the query was skipped; its label is meaningless).
    Simulated teachers read the true reward; a human teacher shows the clips.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> class PrefersTheSecond(Teacher):  # a teacher of your own: label() is all it needs
        ...     def __init__(self):
        ...         self.counts = FeedbackCounts()
        ...     def label(self, pairs):
        ...         n = pairs.batch_size[0]
        ...         self.counts.add(asked=n, labelled=n, equal=0)
        ...         return torch.ones(n), torch.ones(n, dtype=torch.bool)
        >>> teacher = PrefersTheSecond()
        >>> labels, mask = teacher.label(TensorDict(batch_size=[3]))
        >>> labels.tolist(), teacher.counts.as_dict()["asked"], teacher.recover()
        ([1.0, 1.0, 1.0], 3, None)
    """

    counts: FeedbackCounts

    @abc.abstractmethod
    def label(self, pairs: TensorDictBase) -> tuple[torch.Tensor, torch.Tensor]:
        """Labels ``[B]`` and the answered mask ``[B]`` for ``pairs``."""

    def committed(self, slots: torch.Tensor) -> None:  # noqa: B027  (optional hook)
        """The answered pairs of the last ``label`` (or ``recover``) call, in order, went to
        these preference-buffer append numbers. A teacher that keeps its own records
        (a human teacher's database) links them; others need not."""

    def recover(self) -> TensorDictBase | None:
        """Answered pairs that never reached the preference buffer (a run killed while a
        round was open, or labels given offline), with their ``label``; None if none."""
        return None

    def resumed(self) -> bool:
        """A resumed run restored the teacher (after :meth:`load_state_dict`): close what the
        killed run left open and re-read the counts from the teacher's own records.

        Returns:
            True when ``counts`` come from such records (a human teacher's database,
            committed answer by answer): the caller then leaves them as they are. False
            (the default): the counts are the checkpoint's, and the caller adds the labels
            the preference buffer holds beyond it (``PreferenceRound.catch_up``).
        """
        return False

    def asked_pairs(self) -> Iterator[TensorDictBase]:
        """Pairs this teacher was shown that the preference buffer may not hold (a human
        teacher's published rounds, skipped and unanswered queries included): a round
        never asks them again. None by default."""
        return iter(())

    # Hooks a training loop calls whatever the teacher; each does nothing by default.

    def prepare(  # noqa: B027
        self, mean_episode_return: float, segment_length: int, episode_length: int | None
    ) -> None:
        """Before a round: the recent mean true episode return (a simulated teacher
        scales its skip / equal thresholds to it)."""

    def set_status(self, message: str) -> None:  # noqa: B027
        """What the run is doing, for a person waiting to label (the page shows it)."""

    def set_budget(self, used: int, total: int) -> None:  # noqa: B027
        """Queries asked so far out of the run's feedback budget."""

    def close(self) -> None:  # noqa: B027
        """Release what the teacher holds open (a web server, a database)."""

    def state_dict(self) -> dict:
        """Counters (and any state a resumed run needs), for checkpoints."""
        return {"counts": dict(vars(self.counts))}

    def load_state_dict(self, state: dict) -> None:
        self.counts = FeedbackCounts(**state["counts"])
