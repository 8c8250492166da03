# @package _global_
# The documented default of the dubins_reach system (pirl systems, docs/systems/REPORT.md):
#   pirl train +experiment=dubins_reach                  (TD3-PIRL on the turn rate's box [-2, 2])
#   pirl train +experiment=dubins_reach algorithm=pirl episodes=5000 algorithm.lr_decay_episodes=5000
#                                                        (DQN-PIRL on the 3 turn rates, its budget before)
# 8 seeds as one ensemble, tau = tau_D = 2, a wider network than the paper's: 3 x 64 (tuned on
# seeds 0-3 of dubins: the ensemble critic's MSE vs the DP 0.042 and policy gap 0.032, against
# 0.13-0.22 and 0.14-0.20 with the paper's 3 x 32).
# TD3-PIRL with greedy members (algorithm.policy=greedy, as dubins), the targets' WD3 blend
# 0.5 min + 0.5 mean of the twins (target_q=blend) and twice the paper's budget: 10000 episodes
# with the learning rate's cosine over all of them (issue 20 items 1 and 4; docs/systems/
# ABLATION.md, tuning seeds 0-3, K = 4: ensemble critic MSE vs the 11-level DP 0.0047, gap
# 0.0039, median member 0.0095; held out, seeds 2000-2007, K = 8:
# 0.0043, 0.0020 and 0.0075, every target met). DQN-PIRL held out
# missed every target (critic 0.024, gap 0.010, median member 0.029).
defaults:
  - override /algorithm: td3_pirl
  - override /system: dubins_reach
tau: 2.0
tau_D: 2.0
episodes: 10000
num_seeds: 8
progress: false
network:
  hidden: [64, 64, 64]
  periodic_inputs: true   # psi as (cos psi, sin psi): -pi and pi one input (issue 20 item 2)
algorithm:
  policy: greedy          # evaluation only: a member's control (jobs/ensemble_rules.py)
  target_q: blend         # BETA min + (1 - BETA) mean of the twins' targets (WD3)
  target_q_blend: 0.5
  lr_decay_episodes: 10000  # the cosine over the whole budget: set it with episodes=
