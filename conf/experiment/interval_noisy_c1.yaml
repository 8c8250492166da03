# @package _global_
# interval with strong control-dependent noise (issue 23): sigma(u) = 0.8 sqrt(1 + 1 u^2), so
# the optimum is clearly interior (the 5 actions lose to the box; make controls scores every run
# against the DP over 11 levels). interval_noisy is the same with c = 0.5.
defaults:
  - override /system: interval
system:
  control_noise: 1
tau: 2.0
tau_D: 2.0
episodes: 5000
num_seeds: 8
progress: false
