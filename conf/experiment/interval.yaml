# @package _global_
# The documented default of the interval system (pirl systems, docs/systems/REPORT.md):
#   pirl train +experiment=interval                   (DQN-PIRL with the chain's Bellman residual)
#   pirl train +experiment=interval algorithm=pirl    (the PDE residual, the paper's physics)
# 8 seeds as one ensemble, tau = tau_D = 2, 5000 episodes (the paper's budget); the physics term
# is the chain's model-based Bellman residual (algorithm=pirl_bellman, issue 20 item 1), the rest
# the tuned default algorithm=pirl. Tuning seeds 0-7 (docs/systems/ABLATION.md, "interval"):
# with the PDE the members' greedy actions flip on the wrong side of the value's peak near x = 0
# (ensemble gap 0.0062, the median member's 0.0104, both missing issue 20's targets); with the
# Bellman residual, which ties every action's Q to the same next-step value, 0.0012 and 0.0023.
defaults:
  - override /algorithm: pirl_bellman
  - override /system: interval
tau: 2.0
tau_D: 2.0
episodes: 5000
num_seeds: 8
progress: false
