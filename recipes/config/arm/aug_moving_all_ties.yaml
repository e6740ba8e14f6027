# @package _global_
# The demo's run with a teacher whose every answer is "equal" (its threshold above any
# segment's return difference): the labels say nothing, everything else is the same.
reward:
  learned: true
  augment: true
  region: moving
teacher:
  equal_threshold: 1.0e6
arm_name: aug_moving_all_ties
