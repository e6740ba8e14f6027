"""Neural network modules of torchrl_pref."""

from torchrl_pref.modules.encoder import PixelEncoder, random_shift
from torchrl_pref.modules.inference import ensemble_rewards
from torchrl_pref.modules.reward import PixelRewardNet, RewardEnsemble, RewardModel

__all__ = [
    "PixelEncoder",
    "PixelRewardNet",
    "RewardEnsemble",
    "RewardModel",
    "ensemble_rewards",
    "random_shift",
]
