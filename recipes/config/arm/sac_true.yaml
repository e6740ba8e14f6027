# @package _global_
# SAC on the true reward: the ceiling (no feedback, no reward model).
reward:
  learned: false
arm_name: sac_true
