# 4-D safety (issue 12, system 5): the classic cart-pole (Gymnasium CartPole-v1 physics:
# Barto, Sutton & Anderson 1983, corrected by Florian 2007; explicit Euler) with noise on the
# two velocities. State [x, x_dot, theta, theta_dot]; safe |x| < 2.4, |theta| < 12 deg.
# No grid DP (4-D): ground truth is Monte Carlo; nominal() is the LQR baseline.
_target_: pirl_cli.systems.cartpole.CartPole
name: cartpole
dt: 0.02                # Gymnasium's tau; tau = 2 s is 100 steps
gravity: 9.8
masscart: 1.0
masspole: 0.1
length: 0.5             # half the pole's length
force_mag: 10.0         # |F| <= force_mag (N)
action_levels: 5        # actions: linspace(-force_mag, force_mag, 5) = {-10, -5, 0, 5, 10}
actions: null           # or an explicit list within [-force_mag, force_mag]
sigma: [0.5, 0.5]       # [s_x_dot, s_theta_dot]: diffusion [4, 2], zero rows for x, theta
x_max: 2.4
theta_max: 0.20943951023931953   # 12 deg = 12 * 2 pi / 360
lqr_Q: [0.1, 0.1, 30.0, 1.0]     # nominal LQR: Q = diag(lqr_Q), R = lqr_R (tuned: SYSTEMS.md)
lqr_R: 0.01
omega_D: null           # null: [[-x_max, x_max], [-1, 1], [-theta_max, theta_max], [-1, 1]]
omega_P: null           # null: the same box
omega_B: null           # null: the four faces x = +-x_max, theta = +-theta_max over omega_P
evaluation:
  critic: slice_theta
  policy: sample1000
  sets:
    slice_theta: {grid: [0.0, 0.0, [-0.2, 0.2, 21], [-1.0, 1.0, 21]]}
    slice_x: {grid: [[-2.3, 2.3, 21], [-1.0, 1.0, 21], 0.0, 0.0]}
    sample1000: {sample: 1000, seed: 0}
state_names: [x, x_dot, theta, theta_dot]
