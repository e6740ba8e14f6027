"""Preference data: the trajectory store and the persistent preference buffer."""

from torchrl_pref.data.preferences import PreferenceBuffer
from torchrl_pref.data.segments import TrajectoryStore

__all__ = ["PreferenceBuffer", "TrajectoryStore"]
