# @package _global_
# The documented default of the planar system (pirl systems, docs/systems/SYSTEMS.md):
#   pirl train +experiment=planar                    (TD3-PIRL on the control box)
#   pirl train +experiment=planar algorithm=pirl     (DQN-PIRL on the 5 x 5 action grid)
# 8 seeds as one ensemble, tau = tau_D = 2, 5000 episodes (the paper's budget).
# TD3-PIRL (issue 20): DQN-PIRL's tuned levers left planar off issue 20's targets (tuning seeds
# 0-15, docs/systems/ABLATION.md: the best ensemble gap 0.0106 on seeds 8-15; held out: critic
# MSE 0.023, gap 0.041, its policy below the baseline's 0.808), while TD3-PIRL (issue 23's
# defaults, tuned on seeds 0-3) met every one of them on the held-out seeds 2000-2007
# (docs/systems/controls/REPORT.md: ensemble critic MSE 0.0012, gap 0.0039, the median
# member's 0.0088, policy 0.8266 against the baseline's 0.808). It trains about 10x longer.
defaults:
  - override /algorithm: td3_pirl
  - override /system: planar
tau: 2.0
tau_D: 2.0
episodes: 5000
num_seeds: 8
progress: false
