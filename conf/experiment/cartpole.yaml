# @package _global_
# The documented default of the cartpole system (pirl systems, docs/systems/REPORT.md):
#   pirl train +experiment=cartpole                  (TD3-PIRL on the force's box [-10, 10])
#   pirl train +experiment=cartpole algorithm=pirl tau_D=1.0   (DQN-PIRL, the previous default)
# 8 seeds as one ensemble, tau = tau_D = 2 (100 steps of dt = 0.02: the data term and the actor
# see every h of the evaluation), 5000 episodes, inputs normalised (network.normalize_inputs:
# the pole's angle spans +-0.21 rad against the cart's +-2.4 m). TD3-PIRL with the clipped
# double Q's min in its targets (algorithm.target_q=min) and each member acting greedily on its
# critic over its actor's control and the 11-level grid (algorithm.policy=greedy), issue 20;
# docs/systems/ABLATION.md: tuning seeds 0-1 (K = 2): ensemble 0.8311 on sample1000 against the
# LQR's 0.8250, ensemble critic MSE vs its policy's Monte Carlo 0.0048; held out (seeds
# 2000-2007, K = 8): ensemble 0.8413 against the LQR's 0.8250, critic MSE vs its Monte Carlo
# 0.0017 (both issue-20 targets met). DQN-PIRL (tau_D = 1, the previous default) held out:
# ensemble 0.52-0.57, critic MSE vs its Monte Carlo 0.47-0.68.
defaults:
  - override /algorithm: td3_pirl
  - override /system: cartpole
tau: 2.0
tau_D: 2.0
episodes: 5000
num_seeds: 8
progress: false
network:
  normalize_inputs: true
algorithm:
  target_q: min           # the target twins' min (TD3's clipped double Q): cart-pole's critics
                          # were optimistic with the mean (docs/systems/ABLATION.md)
  policy: greedy          # evaluation only: a member's control (jobs/ensemble_rules.py)
