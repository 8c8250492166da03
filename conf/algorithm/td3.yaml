# TD3 without the physics (lam = mu = 0): the actor-critic counterpart of algorithm=dqn.
defaults:
  - td3_pirl
  - _self_
name: td3
lam: 0.0
mu: 0.0
