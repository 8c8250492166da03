# TD3 without the physics (lam = mu = 0, no Bellman term): the actor-critic counterpart of
# algorithm=dqn. The rest as td3_pirl (its targets: the grid's max of the twins' mean, clipped).
defaults:
  - td3_pirl
  - _self_
name: td3
physics: pde            # with lam = 0: no physics term (td3_pirl's default is the Bellman term)
lam: 0.0
mu: 0.0
