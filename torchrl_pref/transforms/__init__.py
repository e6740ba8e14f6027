"""TensorDict transforms of torchrl_pref: the paper's augmentation, frame preparation, and
PEBBLE's state-entropy reward."""

from torchrl_pref.transforms.motion_mask import MotionMaskAugment
from torchrl_pref.transforms.state_entropy import StateEntropyReward

__all__ = ["MotionMaskAugment", "StateEntropyReward"]
