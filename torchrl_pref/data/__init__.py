"""Preference data: the trajectory store, the persistent preference buffer, ring checkpoints,
the episode cache of the offline studies."""

from torchrl_pref.data.episode_cache import EpisodeCache, episode_record
from torchrl_pref.data.preferences import PreferenceBuffer
from torchrl_pref.data.ring_checkpoint import RingCheckpointer
from torchrl_pref.data.segments import TrajectoryStore

__all__ = [
    "EpisodeCache",
    "PreferenceBuffer",
    "RingCheckpointer",
    "TrajectoryStore",
    "episode_record",
]
