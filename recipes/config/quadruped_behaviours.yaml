# quadruped-walk behaviours for the reward-recovery study: augmented random search (ARS V2-t)
# of a linear policy on the true reward, from the state, no rendering; snapshots along the way.
#   python recipes/quadruped_behaviours.py [seconds=1800]
out_dir: runs/quadruped_ars
seconds: 1800              # the issue's budget: 30 minutes of this CPU
threads: 1
seed: 0
directions: 16             # ARS's N
top: 8                     # b: the best directions kept
step_size: 0.02            # alpha
noise: 0.03                # nu
snapshot_every: 180        # seconds
eval_episodes: 4          # fixed initial states, the same for every snapshot

hydra:
  run:
    dir: ${out_dir}/hydra
