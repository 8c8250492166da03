# 1-D reach (issue 12, system 2): dX = u dt + sigma dW, target T = {x >= target}, C = R.
# Psi* under the optimal u = max(actions) is a first-passage probability
# (pirl_cli.systems.analytic.first_passage_probability). Override: system.target=1.5 system.sigma=0.5
_target_: pirl_cli.systems.reach1d.Reach1D
name: reach1d
problem: reach_avoid
dt: 0.1
sigma: 1.0
target: 2.0             # a: T = {x >= a}; omega_T is its boundary point x = a
actions: [-1.0, 0.0, 1.0]
omega_D: [[-4.0, 2.0]]  # Psi*(2, x) spans 0.004 (x = -4) .. 1 (x = 2)
omega_P: [[-4.0, 2.0]]
omega_T: null           # null: the target's boundary point [[[target, target]]] (value 1)
evaluation:
  critic: grid25
  policy: grid121
  sets:
    grid25: {grid: [[-4.0, 2.0, 25]]}
    grid121: {grid: [[-4.0, 2.0, 121]]}
    sample200: {sample: 200, seed: 0}
state_names: [x]
