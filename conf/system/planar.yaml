# 2-D safety with a 2-D control (issue 13): a planar single integrator (velocity control)
#   dX = u dt + sigma sqrt(1 + c |u|^2) dW,   X in R^2,   u in [-u_max, u_max]^2
# safe: inside the arena |x|, |y| < L and outside the obstacle disc. See docs/systems/SYSTEMS.md.
# DQN uses the action grid (actions: null -> action_levels^2 = 25 controls over the box),
# TD3 (algorithm=td3_pirl) the box itself.
_target_: pirl_cli.systems.planar.Planar
name: planar
dt: 0.1
u_max: 1.0              # control box [-u_max, u_max]^2 (speed per axis)
action_levels: 5        # actions: the 5 x 5 grid of linspace(-u_max, u_max, 5) per input
actions: null           # or an explicit list of [u_x, u_y] within the box
sigma: 0.5              # per-step std sigma sqrt(dt) = 0.158 per axis
control_noise: 0.0      # c: sigma(u) = sigma sqrt(1 + c |u|^2) (c > 0: large controls add noise)
L: 2.0                  # arena |x|, |y| < L
obstacle_center: [0.0, 0.0]
obstacle_radius: 0.6
omega_D: null           # null: [[-L, L], [-L, L]] (obstacle states start terminal)
omega_P: null           # null: the same box
evaluation:
  critic: grid21
  policy: grid81
  sets:
    grid21: {grid: [[-2.0, 2.0, 21], [-2.0, 2.0, 21]]}
    grid81: {grid: [[-2.0, 2.0, 81], [-2.0, 2.0, 81]]}
    sample1000: {sample: 1000, seed: 0}
state_names: [x, y]
