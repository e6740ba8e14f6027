"""Losses of torchrl_pref."""

from torchrl_pref.objectives.preference import PreferenceLoss

__all__ = ["PreferenceLoss"]
