# @package _global_
# The baselines of Figs. 2-3 not covered by fig4: original DQN and reward shaping at tau_D = 2.
# `pirl reproduce` runs this and fig4 (which holds PIRL and PIRL-lambda=0 at tau_D = 2), keeping
# snapshots at 500 / 1000 / 1500 episodes for Fig. 3.
#   pirl train -m +experiment=baselines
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
      algorithm: dqn,reward_shaping
