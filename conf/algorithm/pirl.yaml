# PIRL (Algorithm 1): DQN + PDE residual loss + boundary loss; the tuned default (see README).
# Every key not set here has its default in pirl_cli/config.py (AlgorithmConfig, with what it
# means); those defaults are the paper's settings, algorithm=pirl_paper. Tuned here:
name: pirl
lam: 1.0e-2         # 1e-2 at every tau_D; null = the paper's value for tau_D
                    # (1e-2 at 2.0, 5e-3 at 1.5, 3e-3 at 1.0), as in algorithm=pirl_paper
lr_final: 1.0e-5    # cosine decay of the learning rate 1e-3 -> 1e-5 over lr_decay_episodes
batch_pde: 128      # |S_P| (the paper: 64)
boundary_actions: all    # the boundary conditions on every action (exact for the discrete
                         # chain); greedy = on Q(s, a*) only, the paper's
