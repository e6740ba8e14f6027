# @package _global_
# PEBBLE + the paper's augmentation, blurring the pixels that moved (its equation).
reward:
  learned: true
  augment: true
  region: moving
arm_name: aug_moving
