# @package _global_
# The documented default of the reach1d system (pirl systems, docs/systems/REPORT.md):
#   pirl train +experiment=reach1d
# 8 seeds as one ensemble, tau = tau_D = 2, 5000 episodes (the paper's budget); the rest is the
# tuned default algorithm=pirl.
defaults:
  - override /system: reach1d
tau: 2.0
tau_D: 2.0
episodes: 5000
num_seeds: 8
progress: false
