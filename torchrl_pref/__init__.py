"""torchrl_pref: TorchRL components for preference-based RL from pixels."""

from torchrl_pref.data import PreferenceBuffer, TrajectoryStore
from torchrl_pref.modules import (
    PixelEncoder,
    PixelRewardNet,
    RewardEnsemble,
    RewardModel,
    random_shift,
)
from torchrl_pref.objectives import PreferenceLoss
from torchrl_pref.queries import (
    DisagreementSelector,
    EntropySelector,
    KCenterDisagreementSelector,
    KCenterEntropySelector,
    KCenterSelector,
    QuerySelector,
    UniformSelector,
    make_selector,
    member_preference_probs,
    pair_features,
)
from torchrl_pref.teachers import FeedbackCounts, HumanTeacher, SimulatedTeacher, Teacher
from torchrl_pref.transforms import MotionMaskAugment

__version__ = "0.1.0"

__all__ = [
    "DisagreementSelector",
    "EntropySelector",
    "FeedbackCounts",
    "HumanTeacher",
    "KCenterDisagreementSelector",
    "KCenterEntropySelector",
    "KCenterSelector",
    "MotionMaskAugment",
    "PixelEncoder",
    "PixelRewardNet",
    "PreferenceBuffer",
    "PreferenceLoss",
    "QuerySelector",
    "RewardEnsemble",
    "RewardModel",
    "SimulatedTeacher",
    "Teacher",
    "TrajectoryStore",
    "UniformSelector",
    "__version__",
    "make_selector",
    "member_preference_probs",
    "pair_features",
    "random_shift",
]
