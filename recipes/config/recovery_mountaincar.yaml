# Issue 13's study on MountainCar:
#   python recipes/reward_recovery.py --config-name recovery_mountaincar
# CPU size: 48x48 grey, segments of 25, one reward net per run (members=1; B-Pref: 3),
# at most 4 epochs (B-Pref: 50 with its 97% stop). The full setting is one override away:
#   members=3 epochs=50 size=84 grayscale=false segment=50 device=cuda
defaults:
  - reward_recovery
  - _self_
domain: mountaincar
episodes: 24
budgets: [50, 100, 200, 500, 1000]
teachers: [oracle]         # the noisy teacher runs on the MuJoCo domains only (make study)
seeds: 5
members: 1
ablations: []
score_episodes: 4
out_dir: runs/recovery/${domain}
cache_dir: runs/recovery/cache
