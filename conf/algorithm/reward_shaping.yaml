# DQN with reward shaping: r + c phi(x) on non-terminal steps (DESIGN 3), c = shaping_c; phi is the
# system's shaping term (System.shaping: s (2 - s), s the signed distance to dC over its largest
# value on omega_P; beard: the paper's 1 - x2^2). Refused on reach-avoid systems.
defaults:
  - pirl
  - _self_
name: reward_shaping
lam: 0.0
mu: 0.0
reward: shaped
