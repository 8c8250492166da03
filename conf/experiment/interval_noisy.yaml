# @package _global_
# interval with control-dependent noise (issue 13): sigma(u) = 0.8 sqrt(1 + 0.5 u^2), so large
# controls also add noise and the optimum is interior (the 5 actions lose ~3.6e-3 of the mean
# to the continuous optimum: tests/test_solve_controls.py). make controls trains it by
# algorithm=pirl (5 actions) and algorithm=td3_pirl (the box [-1, 1]).
defaults:
  - override /system: interval
system:
  control_noise: 0.5
tau: 2.0
tau_D: 2.0
episodes: 5000
num_seeds: 8
progress: false
