# PIRL with the chain's model-based Bellman residual in place of the PDE residual (issue 20
# item 1, docs/design.md §9.4, pirl_cli/learn/bellman.py): the tuned default `pirl` otherwise.
#   pirl train +experiment=planar algorithm=pirl_bellman
#   pirl train algorithm=pirl_bellman algorithm.physics=both   (the PDE term too, weight lam)
# Not a default anywhere: the paper's experiments keep physics=pde.
defaults:
  - pirl
  - _self_
name: pirl_bellman
physics: bellman
bellman_weight: 1.0
