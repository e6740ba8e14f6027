# PEBBLE + motion-mask augmentation. Override anything from the command line, e.g.
#   python recipes/pebble_aug.py reward.augment=false collector.total_frames=20000
seed: 0
device: cpu
run_dir: runs/${logger.exp_name}/seed${seed}
resume: null                 # a run directory to continue from its last checkpoint

checkpoint:
  interval: 5000             # frames; also written on SIGINT/SIGTERM and at the end

env:
  domain: mountaincar        # mountaincar | quadruped_walk | sweep_into
  size: 84
  grayscale: false
  frame_stack: 1
  fast_render: true

collector:
  total_frames: 30000
  frames_per_batch: 250
  init_random_frames: 1000   # seed steps with random actions

replay_buffer:
  size: 100000
  batch_size: 256

policy:
  obs: state                 # state (CPU default) | pixels
  hidden: [256, 256]

optim:
  lr: 3.0e-4
  utd_ratio: 1.0             # SAC updates per collected frame
  gamma: 0.99
  tau: 0.005
  alpha_init: 0.1
  min_alpha: 0.01            # temperature floor: keeps exploring after the critic reset
  critic_reset: true

pebble:
  unsupervised_frames: 9000  # state-entropy pre-training, after the seed steps
  knn_k: 5
  num_interact: 5000         # frames between feedback rounds
  max_feedback: 1000
  feedback_per_round: 100
  segment: 50
  selector: disagreement     # the first round is always uniform
  large_batch: 10

reward:
  augment: true              # false: the PEBBLE baseline through the same code path
  sigmas: [1.0, 2.0]
  region: moving
  lambda_inv: 0.6
  members: 3
  use_action: true
  lr: 3.0e-4
  epochs: 50
  batch_pairs: 128

teacher:
  preset: oracle             # oracle | mistake | noisy | skip | myopic | equal

eval:
  interval: 5000
  episodes: 2

logger:
  backend: csv               # csv | wandb | tensorboard | none
  project: torchrl_pref
  exp_name: pebble_aug
