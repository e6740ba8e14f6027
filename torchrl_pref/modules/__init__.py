"""Neural network modules of torchrl_pref."""

from torchrl_pref.modules.reward import PixelRewardNet, RewardEnsemble, RewardModel

__all__ = ["PixelRewardNet", "RewardEnsemble", "RewardModel"]
