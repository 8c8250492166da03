# @package _global_
# planar with control-dependent noise (issue 23): sigma(u) = 0.5 sqrt(1 + |u|^2) (a corner of
# the box, |u|^2 = 2, adds 73% to the noise), so the optimum of the 2-D control leaves the box's
# corners. planar is the same with c = 0.
defaults:
  - override /system: planar
system:
  control_noise: 1.0
tau: 2.0
tau_D: 2.0
episodes: 5000
num_seeds: 8
progress: false
