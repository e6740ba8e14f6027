"""torchrl_pref: TorchRL components for preference-based RL from pixels.

``import torchrl_pref`` loads only the core components (torch, torchrl, tensordict,
numpy, OpenCV, Numba). :class:`HumanTeacher` needs the ``human`` extra (Starlette,
uvicorn) and is imported when first used; the environment factories
(``torchrl_pref.envs``) need the ``envs`` extra. The tooling of the package's own
studies is apart, in ``torchrl_pref.studies``.

The preference buffer serialises its writers with ``fcntl.flock`` (Linux, macOS) or,
where there is no ``fcntl`` (Windows), with ``filelock``'s lock.
"""

from importlib import metadata as _metadata

from torchrl_pref.data import PreferenceBuffer, RingCheckpointer, TrajectoryStore
from torchrl_pref.feedback import (
    DisagreementSelector,
    EntropySelector,
    KCenterDisagreementSelector,
    KCenterEntropySelector,
    KCenterSelector,
    PreferenceRound,
    QuerySelector,
    RewardTrainer,
    RoundResult,
    UniformSelector,
    make_selector,
    member_preference_probs,
    pair_features,
    pair_scores,
    relabel,
    reward_scores,
    step_scores,
)
from torchrl_pref.modules import (
    PixelEncoder,
    PixelRewardNet,
    RewardEnsemble,
    RewardModel,
    ensemble_rewards,
    random_shift,
)
from torchrl_pref.objectives import PreferenceLoss
from torchrl_pref.teachers import FeedbackCounts, SimulatedTeacher, Teacher
from torchrl_pref.transforms import LearnedReward, MotionMaskAugment

#: The installed distribution's version: pyproject.toml is its one source.
__version__ = _metadata.version("torchrl-pref")

__all__ = [
    "DisagreementSelector",
    "EntropySelector",
    "FeedbackCounts",
    "HumanTeacher",
    "KCenterDisagreementSelector",
    "KCenterEntropySelector",
    "KCenterSelector",
    "LearnedReward",
    "MotionMaskAugment",
    "PixelEncoder",
    "PixelRewardNet",
    "PreferenceBuffer",
    "PreferenceLoss",
    "PreferenceRound",
    "QuerySelector",
    "RewardEnsemble",
    "RewardModel",
    "RewardTrainer",
    "RingCheckpointer",
    "RoundResult",
    "SimulatedTeacher",
    "Teacher",
    "TrajectoryStore",
    "UniformSelector",
    "__version__",
    "ensemble_rewards",
    "make_selector",
    "member_preference_probs",
    "pair_features",
    "pair_scores",
    "random_shift",
    "relabel",
    "reward_scores",
    "step_scores",
]


def __getattr__(name: str):
    if name == "HumanTeacher":  # needs the `human` extra: imported on first use
        from torchrl_pref.teachers import HumanTeacher

        return HumanTeacher
    if name == "EpisodeCache":  # study tooling, exported here before 0.2.0
        import warnings

        from torchrl_pref.studies import EpisodeCache

        warnings.warn(
            "torchrl_pref.EpisodeCache moved to torchrl_pref.studies.EpisodeCache.",
            DeprecationWarning,
            stacklevel=2,
        )
        return EpisodeCache
    raise AttributeError(f"module 'torchrl_pref' has no attribute {name!r}")
