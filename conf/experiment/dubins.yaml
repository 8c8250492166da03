# @package _global_
# The documented default of the dubins system (pirl systems, docs/systems/REPORT.md):
#   pirl train +experiment=dubins
# 8 seeds as one ensemble, tau = tau_D = 2, 5000 episodes (the paper's budget); the rest is the
# tuned default algorithm=pirl, except a wider network: 3 x 64 (tuned on seeds 0-3 of dubins:
# the ensemble critic's MSE vs the DP 0.042 and policy gap 0.032, against 0.13-0.22 and
# 0.14-0.20 with the paper's 3 x 32).
defaults:
  - override /system: dubins
tau: 2.0
tau_D: 2.0
episodes: 5000
num_seeds: 8
progress: false
network:
  hidden: [64, 64, 64]
  periodic_inputs: true   # psi as (cos psi, sin psi): -pi and pi one input (issue 20 item 2)
