"""Teachers: who answers the preference queries."""

from torchrl_pref.teachers.base import FeedbackCounts, Teacher
from torchrl_pref.teachers.human import HumanTeacher
from torchrl_pref.teachers.simulated import PRESETS, SimulatedTeacher

__all__ = ["PRESETS", "FeedbackCounts", "HumanTeacher", "SimulatedTeacher", "Teacher"]
