"""Jobs: training, checkpoints, loading a critic, evaluation, the Monte Carlo and solve jobs, the
Hydra tasks and launchers. Imports learn, truth, systems and the base."""
