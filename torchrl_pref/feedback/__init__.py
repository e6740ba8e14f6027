"""The preference round in one place: query selection, asking the teacher, committing the
labels, training the reward (as B-Pref does), its scores, and relabelling the replay buffer."""

from torchrl_pref.feedback.queries import (
    DisagreementSelector,
    EntropySelector,
    KCenterDisagreementSelector,
    KCenterEntropySelector,
    KCenterSelector,
    QuerySelector,
    UniformSelector,
    make_selector,
    member_preference_probs,
    pair_features,
)
from torchrl_pref.feedback.relabel import relabel
from torchrl_pref.feedback.reward_trainer import RewardTrainer
from torchrl_pref.feedback.round import PreferenceRound, RoundResult
from torchrl_pref.feedback.scores import pair_scores, reward_scores, step_scores

__all__ = [
    "DisagreementSelector",
    "EntropySelector",
    "KCenterDisagreementSelector",
    "KCenterEntropySelector",
    "KCenterSelector",
    "PreferenceRound",
    "QuerySelector",
    "RewardTrainer",
    "RoundResult",
    "UniformSelector",
    "make_selector",
    "member_preference_probs",
    "pair_features",
    "pair_scores",
    "relabel",
    "reward_scores",
    "step_scores",
]
