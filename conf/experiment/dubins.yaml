# @package _global_
# The documented default of the dubins system (pirl systems, docs/systems/REPORT.md):
#   pirl train +experiment=dubins                    (TD3-PIRL on the turn rate's box [-2, 2])
#   pirl train +experiment=dubins algorithm=pirl     (DQN-PIRL on the 3 turn rates)
# 8 seeds as one ensemble, tau = tau_D = 2, 5000 episodes (the paper's budget), a wider network
# than the paper's: 3 x 64 (tuned on seeds 0-3 with DQN-PIRL: the ensemble critic's MSE vs the
# DP 0.042 and policy gap 0.032, against 0.13-0.22 and 0.14-0.20 with 3 x 32).
# TD3-PIRL with each member acting greedily on its critic over its actor's control and the
# 11-level grid (algorithm.policy=greedy, issue 20; docs/systems/ABLATION.md, tuning seeds 0-3,
# K = 4): ensemble critic MSE vs the 11-level DP 0.0024, ensemble gap 0.0020, members' gaps
# 0.0016-0.0075 (median 0.0049); the same checkpoint's actors: 0.0073 and 0.009-0.016; DQN-PIRL
# held out missed every target (critic 0.040, gap 0.013, median member 0.070).
defaults:
  - override /algorithm: td3_pirl
  - override /system: dubins
tau: 2.0
tau_D: 2.0
episodes: 5000
num_seeds: 8
progress: false
network:
  hidden: [64, 64, 64]
  periodic_inputs: true   # psi as (cos psi, sin psi): -pi and pi one input (issue 20 item 2)
algorithm:
  policy: greedy          # evaluation only: a member's control (jobs/ensemble_rules.py)
