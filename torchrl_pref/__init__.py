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
    pair_scores,
    relabel,
    reset_critic,
    reward_scores,
    step_scores,
)
from torchrl_pref.modules import (
    HeldRandomPolicy,
    PixelEncoder,
    PixelRewardNet,
    RewardEnsemble,
    RewardModel,
    SeedStepsThenPolicy,
    ensemble_rewards,
    random_shift,
)
from torchrl_pref.objectives import PreferenceLoss, sac_update
from torchrl_pref.teachers import FeedbackCounts, SimulatedTeacher, Teacher
from torchrl_pref.transforms import LearnedReward, MotionMaskAugment, StateEntropyReward

#: The installed distribution's version: pyproject.toml is its one source.
__version__ = _metadata.version("torchrl-pref")

# The face, in PEBBLE's order: what a run builds, phase by phase. Internals (the
# selectors' features, the scoring helpers' parts) stay in their subpackages.
__all__ = [  # noqa: RUF022 (grouped by phase, sorted within a group)
    # seed steps: random actions, then the policy
    "HeldRandomPolicy",
    "SeedStepsThenPolicy",
    # unsupervised pre-training: the kNN state-entropy reward
    "StateEntropyReward",
    # the reward model on pixels, its augmentation and its loss
    "LearnedReward",
    "MotionMaskAugment",
    "PixelEncoder",
    "PixelRewardNet",
    "PreferenceLoss",
    "RewardEnsemble",
    "RewardModel",
    "ensemble_rewards",
    "random_shift",
    # feedback rounds: queries, the teacher's labels, reward training, relabelling
    "DisagreementSelector",
    "EntropySelector",
    "FeedbackCounts",
    "HumanTeacher",
    "KCenterDisagreementSelector",
    "KCenterEntropySelector",
    "KCenterSelector",
    "PreferenceRound",
    "QuerySelector",
    "RewardTrainer",
    "RoundResult",
    "SimulatedTeacher",
    "Teacher",
    "UniformSelector",
    "make_selector",
    "pair_scores",
    "relabel",
    "reward_scores",
    "step_scores",
    # SAC on the learned reward: the critic reset after the first round, the update
    "reset_critic",
    "sac_update",
    # what a run keeps
    "PreferenceBuffer",
    "RingCheckpointer",
    "TrajectoryStore",
    "__version__",
]

#: Names the face exported before 0.2.0 that live in a subpackage now: still importable
#: from here, with a DeprecationWarning naming their home.
_MOVED = {
    "EpisodeCache": "torchrl_pref.studies",
    "member_preference_probs": "torchrl_pref.feedback",
    "pair_features": "torchrl_pref.feedback",
}


def __getattr__(name: str):
    if name == "HumanTeacher":  # needs the `human` extra: imported on first use
        from torchrl_pref.teachers import HumanTeacher

        return HumanTeacher
    if name in _MOVED:
        import importlib
        import warnings

        home = _MOVED[name]
        warnings.warn(
            f"torchrl_pref.{name} moved to {home}.{name}.", DeprecationWarning, stacklevel=2
        )
        return getattr(importlib.import_module(home), name)
    raise AttributeError(f"module 'torchrl_pref' has no attribute {name!r}")
