# @package _global_
# Paper Fig. 3: the learned policy's safety after 500 / 1000 / 1500 episodes for original DQN,
# reward shaping and PIRL (tau_D = 2), 8 seeds; the snapshots are evaluated by `pirl reproduce`.
#   pirl train -m +experiment=fig3
defaults:
  - override /hydra/launcher: joblib
tau: 2.0
tau_D: 2.0
episodes: 1500
num_seeds: 8
snapshots: [500, 1000, 1500]
progress: false
hydra:
  sweeper:
    params:
      algorithm: dqn,reward_shaping,pirl
