# Seeds and arms on this machine: Hydra's joblib launcher, two jobs at a time (give each
# job threads=1 on two cores). python recipes/pebble_aug.py -m hydra/launcher=local seed=0,1
defaults:
  - joblib
  - _self_
n_jobs: 2
