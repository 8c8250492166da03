# PIRL with the paper's settings as DESIGN section 3 states them: Adam at a constant learning
# rate (the toolbox default range; 1e-3, as 1e-2 learned worse here), eta = 1e-3, epsilon from
# 1 decaying by (1 - 2e-4) per step to 0.01, 64/64/64 points, the paper's lambda per tau_D, the
# boundary conditions on Q(s, a*). The tuned default `pirl` differs by the cosine
# learning-rate decay (lr_final), the boundary conditions on every action, lam = 1e-2
# and 128 PDE points; this file undoes those four (the schema's defaults are the paper's).
defaults:
  - pirl
  - _self_
name: pirl_paper
lr_final: null
lam: null                  # the paper's value for tau_D
boundary_actions: greedy   # the paper imposes the boundary conditions on Q(s, a*) only
batch_pde: 64              # |S_P| the paper's
