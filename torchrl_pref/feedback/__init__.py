"""The preference round in one place: query selection, asking the teacher, committing the
labels, training the reward (as B-Pref does), its scores, relabelling the replay buffer,
and PEBBLE's critic reset once the reward is learned."""

from torchrl_pref.feedback.critic_reset import critic_parameters, reset_critic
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
    "critic_parameters",
    "make_selector",
    "member_preference_probs",
    "pair_features",
    "pair_scores",
    "relabel",
    "reset_critic",
    "reward_scores",
    "step_scores",
]
