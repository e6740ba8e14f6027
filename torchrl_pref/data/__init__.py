"""Preference data: the trajectory store, the persistent preference buffer, ring checkpoints."""

from torchrl_pref.data.preferences import PreferenceBuffer
from torchrl_pref.data.ring_checkpoint import RingCheckpointer
from torchrl_pref.data.segments import TrajectoryStore

__all__ = ["PreferenceBuffer", "RingCheckpointer", "TrajectoryStore"]
