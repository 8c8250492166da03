# @package _global_
# Paper Fig. 4: accuracy of the tau = 2 estimate (4a) and unsafe training episodes (4b) when
# trained with tau_D in {1.0, 1.5, 2.0}, with (pirl) and without (pirl_boundary) the PDE loss.
#   pirl train -m +experiment=fig4
defaults:
  - override /hydra/launcher: joblib
tau: 2.0
episodes: 5000
num_seeds: 8
snapshots: [500, 1000, 1500]
progress: false
hydra:
  sweeper:
    params:
      algorithm: pirl,pirl_boundary
      tau_D: 1.0,1.5,2.0
