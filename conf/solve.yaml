# `pirl solve`: the exact maximal safety (or reach-avoid) probability by backward dynamic
# programming, for any system with at most 3 state coordinates (pirl_cli/truth/dp/; 4-D and up: use
# `pirl montecarlo`). Writes solution.h5, the value on every evaluation set of the system
# (--json: mean_<set> and sets.<set>), a figure of the policy set, the closed form where the
# system has one, and with convergence=true the refinement report and a Monte Carlo check.
defaults:
  - system: beard
  - hydra: default
  - _self_

tau: 2.0            # outlook horizon (a whole number of dt steps)
integrator: euler   # euler | rk4: the discrete-time chain the DP solves
resolution: null    # grid points per axis; null = the default (s/12 across faces, s/6 along
                    # open axes, within 2^21 nodes in 3-D: dubins [137, 137, 108])
box: null           # DP grid box; null = the default (safe set, widened where unbounded; a
                    # reach grid cut where the reach probability is below 1e-10)
control_levels: null  # null: maximise over the system's actions; an int L >= 2: over a grid of
                    # L values per control input over system.control_box (linspace(lo, hi, L);
                    # L^m controls for m inputs): the continuous-control optimum up to that grid
                    # (the greedy policy then takes its controls from it)
convergence: false  # also report grid refinement (half spacing, wide box, fine quadrature:
                    # 3 more solves, the half spacing one 2^d times the work; with
                    # control_levels also fine_controls: 2L-1 levels, nesting the grid) and a
                    # Monte Carlo cross-check of the DP-greedy policy
mc_paths: 10000     # paths per test state of the Monte Carlo cross-check
cache: true         # reuse solutions cached under cache_dir
cache_dir: null     # null: $PIRL_CACHE_DIR, else outputs/.cache/dp
threads: null
plot: true
progress: null      # null: a bar on a terminal only; true: always; false: never
seed: 0
