# An existing Ray cluster (needs `pip install 'pirl-cli[ray]'` on every node):
#   ray start --head            # or run on a node of a running cluster / set RAY_ADDRESS
#   pirl train -m hydra/launcher=ray_cluster seed=0,1,2,3
# hydra/launcher=ray (Hydra's own preset) starts a local Ray instance instead. Run directories
# are written by the Ray workers: hydra.sweep.dir must be on a filesystem every node shares.
defaults:
  - ray

ray:
  init:
    address: auto         # the running cluster (RAY_ADDRESS, or the one started on this node)
  remote:
    num_cpus: ${oc.select:threads,1}   # cores per run = pirl's `threads`
