# @package _global_
# The documented default of the cartpole system (pirl systems, docs/systems/REPORT.md):
#   pirl train +experiment=cartpole
# 8 seeds as one ensemble, tau = 2 (100 steps of dt = 0.02), a data horizon tau_D = 1 (50 steps:
# the PDE extrapolates to tau), 5000 episodes, inputs normalised (network.normalize_inputs: the
# pole's angle spans +-0.21 rad against the cart's +-2.4 m); the rest is the tuned default
# algorithm=pirl. Tuning (seeds 0-3, K = 4, then not reported; the policy's Monte Carlo safety on
# sample1000, LQR 0.825): tau_D = 2, 2000 episodes, raw inputs (the previous default) 0.0003
# (held out) and no learning in 1200 episodes with normalised inputs; normalised, tau_D = 0.4,
# 5000 episodes: members 0.08, ensemble 0.43; normalised, tau_D = 1, 5000 episodes: members
# 0.42 +- 0.10, ensemble 0.55. Raw inputs at tau_D = 1 (stopped at ~3500 episodes for time):
# training safe rate 0.43 against 0.64 normalised over episodes 1000-1500, the same (0.69 / 0.68)
# over 2750-3250: the map speeds up the start; most of the gain is tau_D = 1 and the budget.
defaults:
  - override /system: cartpole
tau: 2.0
tau_D: 1.0
episodes: 5000
num_seeds: 8
progress: false
network:
  normalize_inputs: true
