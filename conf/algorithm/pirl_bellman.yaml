# PIRL with the chain's model-based Bellman residual in place of the PDE residual (issue 20
# item 1, docs/design.md §9.4, pirl_cli/learn/bellman.py): the tuned default `pirl` otherwise.
#   pirl train +experiment=planar algorithm=pirl_bellman
#   pirl train algorithm=pirl_bellman algorithm.physics=both   (the PDE term too, weight lam)
# The interval experiment's default (conf/experiment/interval.yaml); the paper's experiments keep
# physics=pde. The rule and batch are the
# ones measured on planar (tuning seeds 0-3, 1500 episodes; issue 20's report): 16 points per
# step, each on every action, 5 truncated-normal nodes across dC's nearest face x 2 cubature
# nodes along it (10 network rows per point and action).
defaults:
  - pirl
  - _self_
name: pirl_bellman
physics: bellman
bellman_weight: 1.0
bellman_rule: cubature3
bellman_nodes: 5
batch_bellman: 16
