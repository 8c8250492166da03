# `pirl montecarlo`: Monte Carlo safety probability Psi^u(tau, x) of a policy on a grid.
defaults:
  - system: beard
  - hydra: default
  - _self_

policy: nominal     # nominal | checkpoint | optimal | constant | random
checkpoint: null    # policy=checkpoint: path of a checkpoint.h5
member: null        # policy=checkpoint: null = every member, an index, or ensemble (greedy on
                    # the members' mean Q)
policy_forward: fast  # policy=checkpoint: the network's inference forward (tanh as
                    # 2 sigmoid(2z) - 1, 5-10x faster) | exact (the training forward bit for bit)
mc_noise: float32   # the dtype the noise is drawn in: float32 (5.7x cheaper draws; the rounding
                    # is far below any standard error) | float64 (the streams before it)
ensemble_rank: median  # policy=checkpoint member=ensemble of a TD3 checkpoint, as evaluate's
                    # default: per input the median of the members' controls (median) | the
                    # member control with the best mean Q_1 (q1) | mean value (value) | the most
                    # central member control (medoid); DQN ensembles are greedy on mean Q
td3_policy: null    # policy=checkpoint of a TD3 checkpoint: each member's control, actor | greedy
                    # (the best of it and the grid for the member's critic); null: the
                    # checkpoint's algorithm.policy
u: 0.0              # policy=constant: the control value
control_levels: null  # policy=optimal: the DP over a grid of this many values per control input
                    # over system.control_box (as pirl solve control_levels=L); null: the
                    # system's actions
grid: null          # an evaluation set of the system (null: its policy set; beard: paper100
                    # or eval10) | custom (box + resolution)
box: null           # grid=custom: one [lo, hi] (or a fixed number) per coordinate
resolution: null    # grid=custom: points per varying coordinate, an int or a list
paths: 100          # Monte Carlo paths per start state
tau: 2.0            # outlook horizon (a whole number of dt steps)
seed: 0
integrator: euler   # euler (one Euler-Maruyama step per dt) | rk4 (RK4 flow + noise)
substeps: 10        # rk4 substeps per dt
threads: null       # torch threads; null = torch's default (all cores)
plot: true          # heatmap PNG with the drift's vector field
progress: null      # null: a bar on a terminal only; true: always; false: never
