# The demo over seeds and arms, two jobs at a time on one machine (hydra/launcher=local, joblib;
# hydra/launcher=ray_cluster or slurm for more machines: docs/scaling.md):
#   python recipes/pebble_aug.py --config-name demo_study -m arm=aug_moving,pebble seed=0,1,2
# Each run goes to runs/demo_study/<arm>_<teacher>/seed<S>; a finished run is skipped, so
# the same command resumes a sweep. `make demo-study` runs every arm of docs/results.md,
# then `recipes/learning_curves.py` aggregates them (rliable).
defaults:
  - demo
  - arm: aug_moving
  - override hydra/launcher: local
  - _self_

threads: 1                   # one torch thread per job: two jobs on two cores
reward:
  threads: 1                 # the reward nets too (`make demo` alone gives them both cores)
skip_finished: true
run_dir: runs/demo_study/${arm_name}_${teacher.preset}/seed${seed}
logger:
  backend: csv
  exp_name: demo_study
hydra:
  sweep:
    dir: runs/demo_study/hydra/${now:%Y-%m-%d_%H-%M-%S}
  job:
    chdir: false
