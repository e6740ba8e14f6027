# Issue 13's study on quadruped-walk: python recipes/reward_recovery.py --config-name recovery_quadruped_walk
# Needs the ARS snapshots first: python recipes/quadruped_behaviours.py (30 minutes).
# CPU size: 48x48 RGB, segments of 25, members=1, at most 4 epochs (full: members=3 epochs=50
# size=84 segment=50 device=cuda). The walk reward reads the state only: r(s).
defaults:
  - reward_recovery
  - _self_
domain: quadruped_walk
grayscale: false
episodes: 32
max_steps: 1000
use_action: false
budgets: [50, 100, 200, 500, 1000]
teachers: [oracle]         # the noisy teacher (mistake) at [200, 1000]: make study
seeds: 5
members: 1
ablations: []
score_episodes: 4
distractor:
  budgets: [50, 200]
out_dir: runs/recovery/${domain}
cache_dir: runs/recovery/cache
