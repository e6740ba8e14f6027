# Seeds and arms as Ray tasks (Hydra's Ray launcher), on the cluster at $RAY_ADDRESS or, when
# it is unset, on a Ray instance started here:
#   RAY_ADDRESS=auto python recipes/pebble_aug.py -m hydra/launcher=ray_cluster seed=0,1,2,3
# Every node needs this checkout and its environment (pip install -e '.[all]') at the same path.
defaults:
  - ray
  - _self_
ray:
  init:
    address: ${oc.env:RAY_ADDRESS,null}
    num_cpus: null           # a local instance's CPUs (null: all of them)
    include_dashboard: false
  remote:                    # each job's resources (Ray task options)
    num_cpus: 1
    num_gpus: 0
