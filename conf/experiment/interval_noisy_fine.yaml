# @package _global_
# interval_noisy with DQN's action set refined to 11 levels over the box [-1, 1] (issue 23
# item 2: the baseline a user tries first against TD3-PIRL): the 5 actions' loss to the
# continuous optimum is the one a finite action set pays, and 11 levels are the DP reference's own
# grid (make controls scores every run against the DP over 11 levels per input). Meant for
# algorithm=pirl; TD3-PIRL ignores the action set (it acts on the box).
defaults:
  - interval_noisy
system:
  actions: [-1.0, -0.8, -0.6, -0.4, -0.2, 0.0, 0.2, 0.4, 0.6, 0.8, 1.0]
