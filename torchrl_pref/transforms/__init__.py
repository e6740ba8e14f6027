"""TensorDict transforms of torchrl_pref."""

from torchrl_pref.transforms.motion_mask import MotionMaskAugment

__all__ = ["MotionMaskAugment"]
