# @package _global_
# The control with no reward model: SAC on -1 a step after the same seed steps and
# pre-training (in MountainCar every step costs until the flag ends the episode).
reward:
  learned: false
  constant: -1.0
arm_name: constant_cost
