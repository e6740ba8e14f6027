"""torchrl_pref: TorchRL components for preference-based RL from pixels."""

from torchrl_pref.modules import PixelRewardNet, RewardEnsemble, RewardModel
from torchrl_pref.objectives import PreferenceLoss
from torchrl_pref.transforms import MotionMaskAugment

__version__ = "0.1.0"

__all__ = [
    "MotionMaskAugment",
    "PixelRewardNet",
    "PreferenceLoss",
    "RewardEnsemble",
    "RewardModel",
    "__version__",
]
