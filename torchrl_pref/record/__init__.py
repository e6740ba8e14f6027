"""What a run records: query clips, rollout videos, and the policy's evaluation."""

from torchrl_pref.record.evaluation import evaluate_policy, rollout_frames

__all__ = ["evaluate_policy", "rollout_frames"]
