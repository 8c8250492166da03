# @package _global_
# The documented default of the planar system (pirl systems, docs/systems/SYSTEMS.md):
#   pirl train +experiment=planar                      (DQN-PIRL on the 5 x 5 action grid)
#   pirl train +experiment=planar algorithm=td3_pirl   (TD3-PIRL on the control box)
# 8 seeds as one ensemble, tau = tau_D = 2, 5000 episodes (the paper's budget); the rest is the
# tuned default algorithm=pirl.
defaults:
  - override /system: planar
tau: 2.0
tau_D: 2.0
episodes: 5000
num_seeds: 8
progress: false
