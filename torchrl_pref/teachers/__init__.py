"""Teachers: who answers the preference queries."""

from torchrl_pref.teachers.base import FeedbackCounts, Teacher
from torchrl_pref.teachers.simulated import PRESETS, SimulatedTeacher

__all__ = ["PRESETS", "FeedbackCounts", "HumanTeacher", "SimulatedTeacher", "Teacher"]


def __getattr__(name: str):
    if name == "HumanTeacher":  # Starlette and uvicorn: the `human` extra
        from torchrl_pref._extras import require

        require("human", "starlette", "uvicorn")
        from torchrl_pref.teachers.human import HumanTeacher

        return HumanTeacher
    raise AttributeError(f"module 'torchrl_pref.teachers' has no attribute {name!r}")
