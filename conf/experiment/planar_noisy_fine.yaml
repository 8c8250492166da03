# @package _global_
# planar_noisy with DQN's action grid refined to 11 x 11 = 121 controls over the box (issue 23
# item 2: the baseline a user tries first against TD3-PIRL; the DP reference's own grid, make
# controls scoring every run against the DP over 11 levels per input) in place of 5 x 5.
# Meant for algorithm=pirl; TD3-PIRL ignores the action set (it acts on the box).
defaults:
  - planar_noisy
system:
  action_levels: 11
