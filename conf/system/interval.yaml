# 1-D safety (issue 12, system 1): dX = u dt + sigma sqrt(1 + c u^2) dW, safe set (-L, L).
# With control_noise c = 0 Psi* has a closed form (pirl_cli.systems.analytic.interval_safety).
# Any field can be overridden: system.sigma=0.5 system.control_noise=0.5 system.dt=0.05
_target_: pirl_cli.systems.interval.Interval
name: interval
dt: 0.1
sigma: 0.8
control_noise: 0.0      # c: sigma(u) = sigma * sqrt(1 + c u^2) (large controls add noise)
L: 1.0                  # half-width of the safe set C = (-L, L)
actions: [-1.0, -0.5, 0.0, 0.5, 1.0]
# the sets below default (null) to values derived from L, so that system.L=2 stays consistent
omega_D: null           # null: [[-L, L]], episodes start anywhere in the closure of C
omega_P: null           # null: [[-0.9 L, 0.9 L]], collocation kept 0.1 L inside dC as on beard
                        # (DESIGN 9.2: the chain and the PDE disagree most near dC)
omega_B: null           # null: the two boundary points [[[-L, -L]], [[L, L]]] (value 0)
evaluation:
  critic: grid19
  policy: grid99
  sets:
    grid19: {grid: [[-0.9, 0.9, 19]]}
    grid99: {grid: [[-0.98, 0.98, 99]]}
    sample200: {sample: 200, seed: 0}
state_names: [x]
