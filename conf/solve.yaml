# `pirl solve`: the exact maximal safety probability by backward dynamic programming.
defaults:
  - system: beard
  - hydra: default
  - _self_

tau: 2.0            # outlook horizon (a whole number of dt steps)
integrator: euler   # euler | rk4: the discrete-time chain the DP solves
resolution: null    # grid points per axis; null = the converged default
box: null           # DP grid box; null = the default (safe set, widened where unbounded)
convergence: false  # also report grid refinement and a Monte Carlo cross-check
mc_paths: 10000     # paths per test point of the Monte Carlo cross-check
cache: true         # reuse solutions cached under cache_dir
cache_dir: null     # null: $PIRL_CACHE_DIR, else outputs/.cache/dp
threads: null
plot: true
progress: true
seed: 0
