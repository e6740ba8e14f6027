# B-Pref / PEBBLE settings for dm_control quadruped-walk (GPU scale).
# python recipes/pebble_aug.py --config-name quadruped_walk
defaults:
  - pebble_aug
  - _self_

env:
  domain: quadruped_walk
collector:
  total_frames: 1000000
  frames_per_batch: 1000
  init_random_frames: 1000
replay_buffer:
  size: 1000000
  batch_size: 1024
policy:
  hidden: [1024, 1024]
optim:
  lr: 1.0e-4
pebble:
  unsupervised_frames: 9000
  num_interact: 30000
  max_feedback: 1000
  feedback_per_round: 100
  segment: 50
reward:
  epochs: 50
  batch_pairs: 128
eval:
  interval: 10000
  episodes: 10
logger:
  exp_name: quadruped_walk
