# quadruped-walk at CPU scale: 100k frames of PEBBLE (+ augmentation) within 30 minutes on
# 2 cores (docs/recipe.md, "The paper's domains on 2 cores"). What differs from B-Pref's
# GPU settings (quadruped_walk.yaml), each for the time it costs here:
#   0.5 SAC updates per frame at batch 128 (a 2x256 SAC update: ~10 ms; at batch 256 12-18 ms);
#   4 rounds of 25 labels (100 in all), reward training capped at 10 epochs;
#   64x64 frames drawn without MuJoCo's floor reflection (2.0 ms a frame, not 4.4);
#   evaluations from the same seeded starts, 20 at the end: the start decides much of a
#   return here (random actions: ~500 from an upright start, under 30 from an upturned one).
# python recipes/pebble_aug.py --config-name quadruped_walk_cpu
defaults:
  - pebble_aug
  - _self_

env:
  domain: quadruped_walk
  size: 64
  reflections: false
collector:
  total_frames: 100000
  frames_per_batch: 1000
  init_random_frames: 1000
replay_buffer:
  size: 100000
  batch_size: 128
policy:
  hidden: [256, 256]
  activation: relu
optim:
  lr: 3.0e-4
  utd_ratio: 0.5
pebble:
  unsupervised_frames: 9000
  num_interact: 10000
  max_feedback: 100
  feedback_per_round: 25
  segment: 50
reward:
  epochs: 10
  batch_pairs: 128
eval:
  interval: 10000
  episodes: 3
  final_episodes: 20
  seed: 0                    # every evaluation of every run and arm from the same starts
checkpoint:
  interval: 10000
logger:
  exp_name: quadruped_walk_cpu
