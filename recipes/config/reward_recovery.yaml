# The reward-recovery study: python recipes/reward_recovery.py [key=value ...]
# CPU size (this file): MountainCar, 48x48 grey, 5 seeds, budgets 50 and 200 (~8 min alone on 2 cores).
# Full size (GPU): domain=quadruped_walk size=84 grayscale=false budgets=[50,100,200,500,1000]
#   segment=50 epochs=50 device=cuda   (and likewise domain=sweep_into)
domain: mountaincar
size: 48
grayscale: true
episodes: 16               # collected once (the behaviours in turn), cached under cache_dir
max_steps: 999
data_seed: 0
cache_dir: runs/reward_recovery/cache   # one EpisodeCache per domain/size/seed: rendered once
ars_dir: runs/quadruped_ars  # quadruped-walk's behaviours: ARS snapshots (recipes/quadruped_behaviours.py)
heldout_fraction: 0.25     # of the episodes, never used for training queries
heldout_pairs: 300
score_episodes: null       # held-out episodes for the per-step scores and invariances (null: all)
out_dir: runs/reward_recovery/${domain}
collect_only: false        # true: render the episodes into the cache (and returns.png), train nothing
from_results: null         # a results.csv: rebuild summary.csv and the plot from it, train nothing
from_distractor: null      # with from_results: its distractor.csv (null: the one beside it, if any)

seeds: 5
first_seed: 0              # seeds first_seed .. first_seed + seeds - 1 (tune on 100+, report 0..)
budgets: [50, 200]
variants: [none, moving, static]
ablations: [moving_sigma3, moving_detached]   # at ablation_budget only
ablation_budget: 50
teachers: [oracle]         # presets of SimulatedTeacher: oracle, mistake (eps_mistake=0.1), ...
segment: 25
use_action: true           # r(s, a): MountainCar's true reward charges the action
members: 3
precision: auto            # the reward nets': auto (float32 without native bf16) | float32 | bfloat16
lr: 3.0e-4
epochs: 4                  # the cap; training stops past stop_accuracy (B-Pref)
stop_accuracy: 0.97
batch_pairs: 32
sigmas: [1.0, 2.0]
lambda_inv: 0.6
device: cpu
threads: null             # torch threads (null: torch's default; 1 per study when two run side by side)
distractor:                # the scenery-cue test (distractor.csv); budgets: [] skips it
  budgets: []
  variants: [none, moving, static]
  lambdas: [0.6]           # lambda_I of each augmented variant (none: 0)
  cues: [colour]           # colour (warm vs cool: blur keeps it) | pattern (checkerboard phases: blur removes it)
  strengths: [1.0]         # fraction of training pairs showing the cue (the rest: neutral)
  cue_modes: [label]       # label (the cue follows it) | decorrelated (the cue on the pairs, telling nothing: a control)
  textures: 16             # per family
  use_action: false        # r(s): an action would let the reward tell behaviours apart without the pixels
  reward: env              # what labels the pairs: env (its own reward) | height (MountainCar: the car's height, which frames show)
  stop_on: augmented       # the stop rule reads the augmented pairs too (original: B-Pref's)
  stop_accuracy: 0.97      # null: a fixed distractor.epochs
  epochs: 20

hydra:
  run:
    dir: ${out_dir}/hydra
