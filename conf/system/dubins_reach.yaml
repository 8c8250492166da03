# 3-D reach-avoid (issue 12, system 4): unicycle at constant speed, psi periodic
#   dx = v cos(psi) dt + s_x dW1,  dy = v sin(psi) dt + s_y dW2,  dpsi = omega dt + s_psi dW3
# reach the goal disc while staying inside the box and outside the obstacle disc.
_target_: pirl_cli.systems.dubins.Dubins
name: dubins_reach
problem: reach_avoid
dt: 0.1
v: 1.0                  # speed: 2 length units over tau = 2
actions: [-2.0, 0.0, 2.0]   # turn rates omega (rad/s): turning radius v / 2 = 0.5
sigma: [0.2, 0.2, 0.2]  # [s_x, s_y, s_psi]: per-step std 0.063 (constant diagonal)
L: 2.0                  # arena |x|, |y| < L
obstacle_center: [0.0, 0.0]
obstacle_radius: 0.5
goal_center: [1.25, 0.0]    # target T: |p - goal_center| <= goal_radius
goal_radius: 0.35
omega_D: null           # null: [[-L, L], [-L, L], [-pi, pi]] (obstacle states start terminal)
omega_P: null           # null: the same box
evaluation:
  critic: slice_psi0
  policy: sample1000
  sets:
    slice_psi0: {grid: [[-2.0, 2.0, 21], [-2.0, 2.0, 21], 0.0]}
    slice_psi90: {grid: [[-2.0, 2.0, 21], [-2.0, 2.0, 21], 1.5707963267948966]}
    slice_psi0_fine: {grid: [[-2.0, 2.0, 81], [-2.0, 2.0, 81], 0.0]}
    sample1000: {sample: 1000, seed: 0}
state_names: [x, y, psi]
