# @package _global_
# planar with DQN's action grid refined to 11 x 11 = 121 controls over the box (issue 23
# item 2: the baseline a user tries first against TD3-PIRL; the DP reference's own grid, make
# controls scoring every run against the DP over 11 levels per input) in place of 5 x 5.
# DQN-PIRL (algorithm=pirl), not planar's own TD3-PIRL: TD3-PIRL ignores the action set (it
# acts on the box).
defaults:
  - planar
  - override /algorithm: pirl
system:
  action_levels: 11
