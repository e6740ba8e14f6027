# PEBBLE + motion-mask augmentation. Override anything from the command line, e.g.
#   python recipes/pebble_aug.py reward.augment=false collector.total_frames=20000
defaults:
  - pebble_aug_schema        # each key's type, checked as Hydra composes (recipes/schema.py)
  - teacher: simulated       # teacher=human: label in the browser
  - _self_

seed: 0
arm_name: custom             # a name for the configuration, set by recipes/config/arm/*
device: cpu
run_dir: runs/${logger.exp_name}/seed${seed}
resume: null                 # a run directory to continue from its last checkpoint
skip_finished: false         # true: a run_dir whose summary says it finished is not redone
overwrite: false             # true: a fresh start into a run_dir holding a run deletes that run first
                             # (false: refused by name, its labels kept; continue it with resume=)
threads: null                # torch threads (null: torch's default); 1 per job when jobs run in parallel

checkpoint:
  interval: 5000             # frames; also written on SIGINT/SIGTERM and at the end
  trust_legacy: false        # resume a torchrl_pref 0.1.0 checkpoint (TorchRL unpickles it: only your own)

env:
  domain: mountaincar        # mountaincar | quadruped_walk | sweep_into
  size: 84
  grayscale: false
  frame_stack: 1
  fast_render: true
  reflections: true          # false: MuJoCo's floor/table drawn without its mirrored pass (CPU presets)
  max_steps: null            # episodes truncated after this many steps (null: the domain's limit)

collector:
  total_frames: 30000
  frames_per_batch: 250
  init_random_frames: 1000   # seed steps with random actions
  random_action_repeat: 1    # steps each seed action is held (1: PEBBLE's uniform actions)
  num_workers: 1             # envs stepped in parallel processes (TorchRL's ParallelEnv); one stream each
  backend: local             # local | ray: num_workers remote collectors (TorchRL's RayCollector)
  ray:
    address: null            # a Ray cluster's address ("auto", "ray://host:10001"); null: start one here
    init:                    # further ray.init arguments (for the local instance: its CPUs)
      num_cpus: null
      include_dashboard: false
    remote:                  # each remote collector's resources (Ray actor options)
      num_cpus: 1

replay_buffer:
  size: 100000
  batch_size: 256

policy:
  obs: state                 # state (CPU default) | pixels (DrQ encoder, random shifts)
  hidden: [256, 256]
  activation: tanh           # the MLPs' (TorchRL's MLP default) | relu (B-Pref's, TorchRL's sota SAC)
  feature_dim: 50            # pixel encoder's output (policy.obs=pixels)

optim:
  lr: 3.0e-4
  utd_ratio: 1.0             # SAC updates per collected frame
  gamma: 0.99
  tau: 0.005
  alpha_init: 0.1
  min_alpha: 0.01            # temperature floor: keeps exploring after the critic reset
  critic_reset: true         # PEBBLE: fresh Q-networks after the first feedback round...
  reset_updates: 100         # ...then this many SAC updates (B-Pref's reset_update)

pebble:
  unsupervised_frames: 9000  # state-entropy pre-training, after the seed steps
  knn_k: 5
  entropy_standardise: false  # kNN on per-dimension standardised states (PEBBLE: raw)
  num_interact: 5000         # frames between feedback rounds
  max_feedback: 1000
  feedback_per_round: 100
  segment: 50
  selector: disagreement     # the first round is always uniform
  large_batch: 10

reward:
  learned: true              # false: SAC on the true reward (the ceiling; no feedback)
  constant: null             # with learned=false: every step's reward is this number instead (a control)
  input: pixels              # pixels: CNN members on frames | state: B-Pref's MLP members on states
  augment: true              # false: the PEBBLE baseline through the same code path
  normalise: false           # standardise the learned reward over the buffer at each relabel
  nonpositive: false         # shift it so the buffer's largest is 0 (episodes that end at the goal)
  sigmas: [1.0, 2.0]
  region: moving
  lambda_inv: 0.6
  members: 3
  threads: null              # torch threads while the reward trains and scores (null: as `threads`)
  precision: auto            # auto (the faster on this device: float32 without native bf16) | float32 | bfloat16
  use_action: true
  frame: before              # r(s_t, a_t) reads the frame before the action (PEBBLE) | after
  lr: 3.0e-4
  epochs: 50                 # the cap of epochs per round (B-Pref's reward_update)
  stop_accuracy: 0.97        # B-Pref stops a round's training past this training accuracy
  sampling: permutation      # each member its own order per epoch (B-Pref) | bootstrap
  batch_pairs: 128
  heldout_pairs: 256         # pairs scored against the true reward after each round...
  heldout_every: 5           # ...drawn from every 5th episode, never a query (0: any episode)
  load: null                 # a run's reward_model/: SAC on that reward, no feedback (its frames checked)


eval:
  interval: 5000
  episodes: 2                # per periodic evaluation (and the one after pre-training)
  final_episodes: 10         # the final evaluation, the number a run is judged by
  seed: null                 # every evaluation from the same starts, this seed's (null: new starts each time)
  video: true                # then one more episode, rendered: run_dir/videos and the logger's log_video

logger:
  backend: csv               # csv | wandb | none
  project: torchrl_pref
  exp_name: pebble_aug
  query_videos: 2            # clips of each round's first queries, under run_dir/queries
  group: null                # wandb: the sweep's group (null: <exp_name>-<arm_name>)
  job_type: null             # wandb: null is the teacher's kind (simulated | human)
  name: null                 # wandb: the run's name (null: <exp_name>-<arm_name>-seed<seed>)

hydra:
  run:
    dir: ${run_home:${resume},${run_dir}}/hydra  # Hydra's log and composed config, inside the run (no ./outputs)
