# @package _global_
# PEBBLE without augmentation: the baseline, through the same code path.
reward:
  learned: true
  augment: false
arm_name: pebble
