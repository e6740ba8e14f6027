"""Preference data: the trajectory store, the persistent preference buffer, ring checkpoints
and the integrity checks of what they write."""

from torchrl_pref.data.preference_buffer import PreferenceBuffer
from torchrl_pref.data.ring_checkpoint import RingCheckpointer
from torchrl_pref.data.trajectory_store import TrajectoryStore

__all__ = ["PreferenceBuffer", "RingCheckpointer", "TrajectoryStore"]
