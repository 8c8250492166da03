"""Ground truth: Monte Carlo of a policy, the exact dynamic programme (dp/) and the regret
decomposition. Imports systems and the base utilities, never learn."""
