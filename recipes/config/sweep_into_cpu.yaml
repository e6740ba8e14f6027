# Meta-World sweep-into at CPU scale: 100k frames of PEBBLE (+ augmentation) within 30
# minutes on 2 cores (docs/recipe.md, "The paper's domains on 2 cores"). What differs from
# B-Pref's settings (sweep_into.yaml), each for the time it costs here:
#   0.25 SAC updates per frame at batch 128 (a sweep-into step with its 64x64 frame: ~12 ms);
#   4 rounds of 10 labels (40 in all, every 10k frames), reward training capped at 10 epochs
#   (its env steps alone, 64x64 frame included, take ~12 ms: 20 of the 30 minutes);
#   2x256 SAC nets (B-Pref: 3x256), 64x64 frames drawn without MuJoCo's table reflection;
#   evaluations from the same seeded starts (object and goal positions), 20 at the end.
# python recipes/pebble_aug.py --config-name sweep_into_cpu
defaults:
  - pebble_aug
  - _self_

env:
  domain: sweep_into
  size: 64
  reflections: false
collector:
  total_frames: 100000
  frames_per_batch: 500
  init_random_frames: 1000
replay_buffer:
  size: 100000
  batch_size: 128
policy:
  hidden: [256, 256]
  activation: relu
optim:
  lr: 3.0e-4
  utd_ratio: 0.25
pebble:
  unsupervised_frames: 9000
  num_interact: 10000
  max_feedback: 40
  feedback_per_round: 10
  segment: 50
reward:
  epochs: 10
  batch_pairs: 128
eval:
  interval: 10000
  episodes: 2
  final_episodes: 20
  seed: 0                    # every evaluation of every run and arm from the same starts
checkpoint:
  interval: 10000
logger:
  exp_name: sweep_into_cpu
