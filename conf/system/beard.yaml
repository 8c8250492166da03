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
# evaluation sets (pirl_cli/systems/evalsets.py): the critic is compared with MC of its policy on the
# paper's 10x10 grid (Fig. 4a), the policy's grid mean with Psi*'s on the 100x100 grid (Fig. 1)
evaluation:
  critic: eval10
  policy: paper100
  sets:
    eval10: {grid: [[-1.2, 1.2, 10], [-0.9, 0.9, 10]]}
    paper100: {grid: [[-1.5, 1.5, 100], [-1.2, 1.2, 100]]}
