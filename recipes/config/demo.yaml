# The CPU demo: MountainCar, state policy, pixel reward model, 200 labels, <= 10 min on 2 cores.
# python recipes/pebble_aug.py --config-name demo
defaults:
  - pebble_aug
  - _self_

env:
  domain: mountaincar
  size: 48
  grayscale: true
collector:
  total_frames: 12000
  frames_per_batch: 250
  init_random_frames: 2000
  random_action_repeat: 20
replay_buffer:
  size: 12000
  batch_size: 128
policy:
  hidden: [128, 128]
optim:
  utd_ratio: 0.5
  critic_reset: false
pebble:
  unsupervised_frames: 3000
  entropy_standardise: true
  num_interact: 1500
  max_feedback: 200
  feedback_per_round: 50
  segment: 25
reward:
  use_action: false
  epochs: 10
  batch_pairs: 32
teacher:
  preset: oracle
  equal_threshold: 1.0
eval:
  interval: 2000
  episodes: 2
logger:
  exp_name: demo
