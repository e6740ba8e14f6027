# B-Pref / PEBBLE settings for Meta-World sweep-into (GPU scale).
# python recipes/pebble_aug.py --config-name sweep_into
defaults:
  - pebble_aug
  - _self_

env:
  domain: sweep_into
collector:
  total_frames: 1000000
  frames_per_batch: 500
  init_random_frames: 1000
replay_buffer:
  size: 1000000
  batch_size: 512
policy:
  hidden: [256, 256, 256]
optim:
  lr: 3.0e-4
pebble:
  unsupervised_frames: 9000
  num_interact: 5000
  max_feedback: 10000
  feedback_per_round: 50
  segment: 50
reward:
  epochs: 10
  batch_pairs: 128
eval:
  interval: 10000
  episodes: 10
logger:
  exp_name: sweep_into
