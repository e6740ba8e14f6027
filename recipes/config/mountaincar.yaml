# The paper's MountainCarContinuous setting with PEBBLE's defaults (GPU scale).
# python recipes/pebble_aug.py --config-name mountaincar
defaults:
  - pebble_aug
  - _self_

env:
  domain: mountaincar
collector:
  total_frames: 200000
  frames_per_batch: 999
  init_random_frames: 1000
replay_buffer:
  size: 200000
  batch_size: 512
policy:
  hidden: [256, 256]
optim:
  lr: 3.0e-4
pebble:
  unsupervised_frames: 9000
  num_interact: 5000
  max_feedback: 1000
  feedback_per_round: 100
  segment: 50
reward:
  epochs: 50
  batch_pairs: 128
eval:
  interval: 5000
  episodes: 10
logger:
  exp_name: mountaincar
