# Original DQN: no PDE loss, no boundary loss (lam = mu = 0); everything else as pirl.
defaults:
  - pirl
  - _self_
name: dqn
lam: 0.0
mu: 0.0
