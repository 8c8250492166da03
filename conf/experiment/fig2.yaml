# @package _global_
# Paper Fig. 2: learning curves of original DQN, PIRL with lambda = 0 and PIRL (tau_D = 2),
# 8 seeds each (one ensemble of 8 per setting), the joblib launcher on every core.
#   pirl train -m +experiment=fig2
defaults:
  - override /hydra/launcher: joblib
tau: 2.0
tau_D: 2.0
episodes: 5000
num_seeds: 8
snapshots: [500, 1000, 1500]
progress: false
hydra:
  sweeper:
    params:
      algorithm: dqn,pirl_boundary,pirl
