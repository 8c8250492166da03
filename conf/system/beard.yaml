# The paper's system (DESIGN section 2). Any field can be overridden: system.sigma=0.3
_target_: pirl_cli.systems.beard.Beard
name: beard
dt: 0.1
sigma: 0.2
u_max: 1.0
actions: [-1.0, -0.5, 0.0, 0.5, 1.0]
omega_D: [[-1.5, 1.5], [-1.0, 1.0]]
omega_P: [[-1.5, 1.5], [-0.9, 0.9]]
omega_B:
  - [[-1.5, 1.5], [1.0, 1.0]]
  - [[-1.5, 1.5], [-1.0, -1.0]]
