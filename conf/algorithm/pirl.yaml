# PIRL (Algorithm 1): DQN + PDE residual loss + boundary loss; the tuned default (see README).
# The paper's own settings are algorithm=pirl_paper.
name: pirl
lam: 1.0e-2         # tuned: 1e-2 at every tau_D; null = the paper's value for tau_D
                    # (1e-2 at 2.0, 5e-3 at 1.5, 3e-3 at 1.0), as in algorithm=pirl_paper
mu: 1.0
reward: sparse      # sparse | shaped
shaping_c: 0.05
lr: 1.0e-3
lr_final: 1.0e-5    # cosine decay of the learning rate to lr_final (null = constant): tuned
lr_decay_episodes: 5000  # ... over a member's first lr_decay_episodes episodes, then constant
eta: 1.0e-3         # target-network soft update
replay_capacity: 10000
batch_data: 64      # |S_D|
batch_pde: 128      # |S_P| (tuned; the paper: 64)
batch_boundary: 64  # |S_B| (half at h = 0, half on the lateral boundary)
learning_starts: 64 # gradient steps start once a member's replay holds this many transitions
eps_start: 1.0
eps_decay: 2.0e-4   # epsilon <- max(eps_min, epsilon * (1 - eps_decay)) every step
eps_min: 0.01
boundary_eps: 0.0   # eps of l_eps; 0 = the indicator 1[x in C] (the paper's experiments)
boundary_lateral: 0.5  # fraction of S_B on the lateral boundary dC (the paper: one half)
boundary_actions: all    # tuned: the boundary conditions on every action (exact for the
                         # discrete chain); greedy = on Q(s, a*) only, the paper's
double_q: false     # double-DQN target r + Qhat(s', argmax_a Q(s', a)) (tried: not better)
