# PIRL with the boundary loss only (lam = 0, mu = 1): the "PIRL lambda=0" of the paper's Fig. 2.
defaults:
  - pirl
  - _self_
name: pirl_boundary
lam: 0.0
