# Seeds and arms as Slurm jobs (Hydra's submitit launcher), one job array per sweep:
#   python recipes/pebble_aug.py -m hydra/launcher=slurm hydra.launcher.partition=gpu seed=0,1,2
defaults:
  - submitit_slurm
  - _self_
partition: null              # the cluster's partition
timeout_min: 720
cpus_per_task: 8
gpus_per_node: 1             # device=cuda runs; 0 for CPU jobs
tasks_per_node: 1
mem_gb: 32
array_parallelism: 20        # jobs of the sweep running at once
