# DQN with reward shaping: r + c (1 - x2^2) on non-terminal steps (DESIGN 3), c = shaping_c.
defaults:
  - pirl
  - _self_
name: reward_shaping
lam: 0.0
mu: 0.0
reward: shaped
