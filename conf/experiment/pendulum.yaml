# @package _global_
# The documented default of the pendulum system (pirl systems, docs/systems/REPORT.md):
#   pirl train +experiment=pendulum
# 8 seeds as one ensemble, tau = tau_D = 2, 5000 episodes (the paper's budget), a 3 x 64 network;
# the rest is the tuned default algorithm=pirl. Tuning (seeds 0-3, K = 4, then not reported):
# ensemble critic MSE vs the DP / policy gap 0.0067 / 0.0022 with 3 x 32, 0.0042 / 0.0035 with
# 3 x 64; network.normalize_inputs=true 0.0094 / 0.0013 and lam=0.03 0.0116 / 0.0069 (3 x 32).
defaults:
  - override /system: pendulum
tau: 2.0
tau_D: 2.0
episodes: 5000
num_seeds: 8
progress: false
network:
  hidden: [64, 64, 64]
