# @package _global_
# PEBBLE + the augmentation, blurring the unchanged pixels (the paper's prose).
reward:
  learned: true
  augment: true
  region: static
arm_name: aug_static
