# 2-D safety (issue 12, system 3): damped, noisy, torque-limited inverted pendulum
#   d theta = omega dt + s_theta dW1
#   d omega = ((g/l) sin(theta) - b omega + u/(m l^2)) dt + s_omega dW2,   |u| <= u_max
# safe |theta| < theta_max. The torque holds the pendulum only up to asin(u_max/(m g l)) =
# 0.41 rad, so Psi*(2, .) goes from 1 to 0 across omega_D (docs/systems/SYSTEMS.md).
_target_: pirl_cli.systems.pendulum.Pendulum
name: pendulum
dt: 0.1
g: 10.0                 # Gymnasium Pendulum-v1's g, m, l
l: 1.0
m: 1.0
b: 0.1                  # viscous damping (1/s)
u_max: 4.0              # torque limit (N m)
action_levels: 5        # actions: linspace(-u_max, u_max, action_levels) = {-4,-2,0,2,4}
actions: null           # or an explicit list within [-u_max, u_max]
sigma: [0.1, 0.6]       # [s_theta, s_omega] (constant diagonal: the DP's exact scheme)
theta_max: 0.6          # rad (34 deg)
kp: null                # nominal saturated PD; null: 2 m g l = 20
kd: null                # null: m l^2 (2 sqrt(g/l) - b) = 6.22 (critically damped)
omega_D: [[-0.6, 0.6], [-2.0, 2.0]]
omega_P: [[-0.6, 0.6], [-2.0, 2.0]]
omega_B: null           # null: the faces theta = +-theta_max, omega over omega_P's range
evaluation:
  critic: grid11
  policy: grid101
  sets:
    grid11: {grid: [[-0.5, 0.5, 11], [-2.0, 2.0, 11]]}
    grid101: {grid: [[-0.6, 0.6, 101], [-2.0, 2.0, 101]]}
    sample1000: {sample: 1000, seed: 0}
state_names: [theta, omega]
