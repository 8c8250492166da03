"""Where in the horizon a checkpoint's critic departs from the exact DP (docs/systems/ABLATION.md):
the ensemble's and each member's critic MSE against ``Psi*`` on the critic set's states in C
minus T (as ``pirl evaluate`` scores them), at remaining horizons ``h = n dt`` from a few steps
to ``tau``, with the ensemble's mean error.

    .venv/bin/python docs/systems/critic_by_horizon.py RUN/checkpoint.h5 [greedy|actor]

The chain is undiscounted, so a per-step bias of the targets (the max over a noisy critic's
candidates up, the twins' min down) is carried back step by step: an error that grows with
``n`` is the targets', one that is there at every ``n`` the network's. The DP is the cached one
of ``pirl evaluate`` (every step's value is in it; a TD3 checkpoint's over 11 levels per
control input, a DQN checkpoint's over its actions); systems with at most 3 state dimensions.
The second argument sets a TD3 checkpoint's members' control (``td3_policy``; default greedy).
"""

from __future__ import annotations

import sys

import numpy as np
import torch

from pirl_cli.config import whole_steps
from pirl_cli.jobs.critic import Critic
from pirl_cli.jobs.evaluate import TD3_CONTROL_LEVELS
from pirl_cli.jobs.montecarlo import exact_solution


def main(argv: list[str]) -> int:
    if not argv or argv[0].startswith("-"):
        print(__doc__)
        return 2
    critic = Critic.load(argv[0])
    if critic.family == "td3":
        critic.td3_policy = argv[1] if len(argv) > 1 else "greedy"
    system = critic.system
    n_tau = whole_steps(float(critic.cfg.tau), system.dt, "tau")  # as pirl evaluate's
    sol = exact_solution(system, n_tau,
                         control_levels=TD3_CONTROL_LEVELS if critic.family == "td3" else None)
    cs = system.eval_set()
    x = cs.starts.to(torch.float64)
    scored = (system.is_safe(x) & ~system.in_target(x)).numpy()
    print(f"{argv[0]}: critic set {cs.name}, {int(scored.sum())} states in C minus T; "
          f"members' control: {getattr(critic, 'td3_policy', 'greedy')}")
    print("   n  ensemble MSE  (mean error)   members' MSE                 Psi* mean")
    with torch.no_grad():
        for n in sorted({2, n_tau // 4, n_tau // 2, 3 * n_tau // 4, n_tau} - {0}):
            v = critic.value(n * system.dt, x).double().numpy()  # [K, S]
            exact = sol.value(n, x).double().numpy()
            d = (v.mean(0) - exact)[scored]
            members = [float(np.mean(((vk - exact)[scored]) ** 2)) for vk in v]
            print(f"{n:4d}  {np.mean(d ** 2):12.4f}  ({d.mean():+.4f})     "
                  f"{' '.join(f'{q:.4f}' for q in members):28s} {exact[scored].mean():.3f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
