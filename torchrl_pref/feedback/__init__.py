"""The preference round (select, ask, commit, train) and relabelling of a replay buffer."""

from torchrl_pref.feedback.relabel import relabel
from torchrl_pref.feedback.round import PreferenceRound, RoundResult

__all__ = ["PreferenceRound", "RoundResult", "relabel"]
