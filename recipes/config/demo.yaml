# The CPU demo: PEBBLE + augmentation on MountainCar from a pixel reward model, a state
# policy, 200 simulated labels. A run alone on 2 CPU cores: 5.0 min on an Intel Xeon with AMX
# (299.5 s), 4.8 min on an AMD EPYC with AVX2 only (285.8 s; that VM's speed drifts: 4.5-8.8
# min measured across sessions; docs/recipe.md, per CPU kind).
#   python recipes/pebble_aug.py --config-name demo [teacher=human] [reward.augment=false]
defaults:
  - pebble_aug
  - _self_

# One torch thread for collection and SAC (two made its small MLPs slower), both cores for
# the reward nets' convolutions (1.8x faster training on a 2-core AMD EPYC, AVX2). The
# documented sweep (demo_study) runs two jobs at a time with one thread each; on that CPU its
# seed 0 gave `make demo`'s final eval bit for bit (93.8427864074707), which other CPUs need not.
threads: 1

env:
  domain: mountaincar
  size: 48                   # the car is still a few pixels wide; 3x cheaper than 84
  grayscale: true
collector:
  total_frames: 30000        # tuned on seeds 100-105: 5 of 6 reach the flag (20000: runs find the swing too late)
  frames_per_batch: 250
  init_random_frames: 4000   # held random actions reach the flag in most episodes
  random_action_repeat: 20
replay_buffer:
  size: 30000
  batch_size: 128
policy:
  hidden: [128, 128]
  activation: relu           # B-Pref's SAC's; an update ~10% cheaper than tanh on an AVX2 CPU
optim:
  utd_ratio: 0.5
  critic_reset: false        # PEBBLE's reset wiped the swinging policy in a prototype here
pebble:
  unsupervised_frames: 2000
  entropy_standardise: true  # velocity is 20x smaller than position
  num_interact: 1500
  max_feedback: 200
  feedback_per_round: 50
  segment: 50
reward:
  threads: 2
  use_action: false          # r(s): a person sees the car, not the fuel
  normalise: true
  nonpositive: true          # every step costs: arriving at the flag beats hovering below it
  epochs: 5
  batch_pairs: 32
teacher:
  preset: goal               # sees the flag, not the fuel (teacher.preset=oracle: B-Pref's)
eval:
  interval: 2000
  episodes: 2
  final_episodes: 10
logger:
  exp_name: demo
