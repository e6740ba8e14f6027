"""TensorDict transforms of torchrl_pref: the paper's augmentation, frame preparation,
PEBBLE's state-entropy reward, and a learned reward for any TorchRL env."""

from torchrl_pref.transforms.learned_reward import LearnedReward
from torchrl_pref.transforms.motion_mask import MotionMaskAugment
from torchrl_pref.transforms.perturbations import ColourJitter, GaussianBlur, RandomOverlay
from torchrl_pref.transforms.state_entropy import StateEntropyReward

__all__ = [
    "ColourJitter",
    "GaussianBlur",
    "LearnedReward",
    "MotionMaskAugment",
    "RandomOverlay",
    "StateEntropyReward",
]
