# The fair distractor test (issue 25): python recipes/reward_recovery.py --config-name distractor [domain=...]
# A scenery cue gives the label away on 100% or 80% of the training pairs; the reward reads
# pixels only, trains a fixed 10 epochs, and is scored in float32 on held-out pairs with the
# cue kept, absent and inverted. Why fixed: a segment's first frame has no predecessor and is
# kept unaugmented (s_0), so a static cue stays readable in every augmented segment and a stop
# rule on the augmented pairs' accuracy fired after 1-2 epochs at lambda_I 0.6 (tried first). CPU size: 48x48, segments
# of 25, one member, 50 labels. Per domain, the episodes of its recovery config:
#   domain=mountaincar (grey, 16 episodes)
#   domain=sweep_into grayscale=false episodes=28 max_steps=500
#   domain=quadruped_walk grayscale=false episodes=32 max_steps=1000 (ARS snapshots first)
defaults:
  - reward_recovery
  - _self_
budgets: []                # the recovery study is not run: the distractor test alone
ablations: []
members: 1
precision: float32
seeds: 5
distractor:
  budgets: [50]
  variants: [none, moving, static, static_first, static_blur_jitter_first, static_overlay_first]
  lambdas: [0.6, 2, 5]
  cues: [colour, pattern]
  strengths: [1.0, 0.8]     # the study ran 0.8 at lambdas=[2] only (CPU time); 0.0 is the
                            # cue-free control (docs/results.md ran it with variants=[none])
  textures: 16
  use_action: false
  reward: env              # MountainCar: reward=height (its env reward is mostly the unseen fuel cost)
  stop_on: augmented
  stop_accuracy: null      # a fixed number of epochs
  epochs: 10
out_dir: runs/distractor/${domain}
cache_dir: runs/recovery/cache
