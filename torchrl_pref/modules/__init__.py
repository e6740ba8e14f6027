"""Neural network modules of torchrl_pref."""

from torchrl_pref.modules.encoder import PixelEncoder, random_shift
from torchrl_pref.modules.exploration import HeldRandomPolicy, SeedStepsThenPolicy
from torchrl_pref.modules.inference import ensemble_rewards
from torchrl_pref.modules.reward import PixelRewardNet, RewardEnsemble, RewardModel, StateRewardNet

__all__ = [
    "HeldRandomPolicy",
    "PixelEncoder",
    "PixelRewardNet",
    "RewardEnsemble",
    "RewardModel",
    "SeedStepsThenPolicy",
    "StateRewardNet",
    "ensemble_rewards",
    "random_shift",
]
