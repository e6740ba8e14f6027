"""Losses of torchrl_pref, and the SAC step the recipe takes on TorchRL's ``SACLoss``."""

from torchrl_pref.objectives.preference import PreferenceLoss
from torchrl_pref.objectives.sac import pixel_sac_losses, sac_update

__all__ = ["PreferenceLoss", "pixel_sac_losses", "sac_update"]
