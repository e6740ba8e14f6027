"""torchrl_pref: TorchRL components for preference-based RL from pixels."""

from torchrl_pref.transforms import MotionMaskAugment

__version__ = "0.1.0"

__all__ = ["MotionMaskAugment", "__version__"]
