"""Losses of torchrl_pref, and the trainer that runs the preference loss as B-Pref does."""

from torchrl_pref.objectives.preference import PreferenceLoss
from torchrl_pref.objectives.trainer import RewardTrainer

__all__ = ["PreferenceLoss", "RewardTrainer"]
