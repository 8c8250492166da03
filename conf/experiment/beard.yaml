# @package _global_
# The paper's system as one of the systems (pirl systems, make controls): beard at
# tau = tau_D = 2 with the paper's budget (5000 episodes), 8 seeds as one ensemble.
defaults:
  - override /system: beard
tau: 2.0
tau_D: 2.0
episodes: 5000
num_seeds: 8
progress: false
