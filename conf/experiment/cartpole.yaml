# @package _global_
# The documented default of the cartpole system (pirl systems, docs/systems/REPORT.md):
#   pirl train +experiment=cartpole
# 8 seeds as one ensemble, tau = tau_D = 2, 2000 episodes (cart-pole: 100 steps per episode,
# dt = 0.02, so fewer episodes); the rest is the tuned default algorithm=pirl.
defaults:
  - override /system: cartpole
tau: 2.0
tau_D: 2.0
episodes: 2000
num_seeds: 8
progress: false
