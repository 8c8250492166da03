# pirl's primary config. Every key here can be overridden on the command line:
#   pirl train system=beard tau_D=1.0 lam=5e-3 seed=3
# Types are checked against the structured schema in pirl_cli/config.py (PirlConfig), which
# holds every default. The values below equal those defaults: they are repeated on purpose, as
# the one-page list of a run's keys with what each means (tau_D, lam and mu are interpolations,
# which the schema does not hold).
defaults:
  - pirl_schema
  - system: beard
  - network: mlp
  - algorithm: pirl
  - hydra: default
  - _self_

tau: 2.0            # outlook horizon: the PDE is imposed on [0, tau], estimates are for tau
tau_D: ${tau}       # data horizon: episodes start with tau_D remaining (tau_D <= tau)
lam: ${algorithm.lam}   # PDE-loss weight lambda; null = the paper's value for this tau_D
mu: ${algorithm.mu}     # boundary-loss weight mu
episodes: 5000      # episodes per member (seed)
seed: 0             # member k uses seed + k
num_seeds: 1        # K independent runs trained together in one process (an ensemble)
device: cpu
dtype: float32
threads: 1          # torch intra-op threads (1 is fastest for these tiny networks)
progress: null      # progress on stderr: null = a bar on a terminal only, true = always
                    # (plain lines when not a terminal), false = never
checkpoint_every: 500   # episodes between checkpoints (and one at the end)
snapshots: []       # episode counts at which to keep a copy: checkpoint_ep{E}.h5
resume: null        # path of a checkpoint.h5 to continue from
overwrite: false    # true: empty a run directory that holds another run's results first
logger: none        # none | tensorboard (pip install 'pirl-cli[tensorboard]'; logdir: run dir)
