# @package _global_
# The documented default of the pendulum system (pirl systems, docs/systems/REPORT.md):
#   pirl train +experiment=pendulum                   (DQN-PIRL with the chain's Bellman residual)
#   pirl train +experiment=pendulum algorithm=pirl    (the PDE residual, the paper's physics)
# 8 seeds as one ensemble, tau = tau_D = 2, 5000 episodes (the paper's budget), a 3 x 64 network;
# the rest is the tuned default algorithm=pirl. Tuning (seeds 0-3, K = 4, then not reported):
# ensemble critic MSE vs the DP / policy gap 0.0067 / 0.0022 with 3 x 32, 0.0042 / 0.0035 with
# 3 x 64; network.normalize_inputs=true 0.0094 / 0.0013 and lam=0.03 0.0116 / 0.0069 (3 x 32).
# The physics term (issue 20 item 1; docs/systems/ABLATION.md, "pendulum"; tuning seeds 0-7,
# K = 8): the PDE (algorithm=pirl, the default before) ensemble critic MSE 0.0037, gap 0.0029,
# the median member's 0.0067; the chain's Bellman residual (algorithm=pirl_bellman) 0.0010,
# 0.0021, 0.0038.
defaults:
  - override /algorithm: pirl_bellman
  - override /system: pendulum
tau: 2.0
tau_D: 2.0
episodes: 5000
num_seeds: 8
progress: false
network:
  hidden: [64, 64, 64]
