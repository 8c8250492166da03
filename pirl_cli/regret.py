"""Where a policy loses to the optimum: the performance-difference decomposition (DESIGN 5).

For the discrete-time chain with ``V*_n`` the DP value and ``Q*_n(x, a) = E[V*_{n-1}(x') | x, a]``
(``V*_n = 1[x in C] max_a Q*_n``), telescoping along the paths of a policy ``pi`` gives, for every
start ``x``,

    Psi*(N dt, x) - Psi^pi(N dt, x)
        = E^pi[ sum_{k=0}^{N-1} 1[X_0..X_k in C] * (max_a Q*_{N-k}(X_k, a) - Q*_{N-k}(X_k, pi)) ].

Each term is the *regret* of the action the policy takes with ``N - k`` steps to go, weighted by
the chance of still being safe then (for reach-avoid: in C minus T, not yet absorbed, with
``V*`` the reach-avoid value). So the policy's optimality gap on a grid splits into one
non-negative number per step, which tells whether a learned policy loses early (large ``n``,
e.g. beyond the data horizon ``tau_D``) or late, and, mapped over start states, where.
Exact up to the DP's own discretisation error and the Monte Carlo noise of the paths.
"""

from __future__ import annotations

import numpy as np
import torch

from .dp import DPSolution
from .montecarlo import Policy
from .systems.base import System


def regret_decomposition(
    system: System,
    policy: Policy,
    sol: DPSolution,
    starts: torch.Tensor,
    paths: int,
    *,
    generator: torch.Generator,
) -> tuple[np.ndarray, np.ndarray, float]:
    """Per-step expected regret of ``policy`` along its own Euler paths, against ``sol``.

    Args:
        system: the system ``sol`` was solved for (Euler--Maruyama steps, the training chain).
        policy: ``policy(n_remaining [B], x [B, n]) -> u [B, m]``, taking actions of
            ``system.actions`` (any other value is an error).
        sol: the exact DP solution with ``N = sol.n_steps`` steps (integrator ``euler``).
        starts: start states ``[S, n]``.
        paths: paths per start.
        generator: the noise generator (seeded: the same arguments repeat the result).

    Returns:
        ``(per_step, per_start, se)``: ``per_step [N]`` the grid-mean regret with ``n = N - k``
        steps to go, ``k = 0..N-1`` (its sum estimates the grid-mean gap ``Psi* - Psi^pi``);
        ``per_start [S]`` each start's summed regret; ``se`` the standard error of the sum.
    """
    if sol.settings.get("integrator", "euler") != "euler":
        raise ValueError("regret_decomposition simulates Euler steps; solve with integrator=euler")
    N = sol.n_steps
    acts = system.actions.to(torch.float64)
    starts = torch.as_tensor(starts, dtype=torch.float64)
    S = starts.shape[0]
    x = starts.repeat_interleave(int(paths), dim=0)
    # a path contributes while it is in C \ T (T: reach-avoid; absorbing with value 1)
    alive = system.is_safe(x) & ~system.in_target(x)
    total = torch.zeros(x.shape[0], dtype=torch.float64)
    per_step = np.zeros(N)
    with torch.no_grad():
        for k in range(N):
            n = N - k
            q = sol.q_values(n, x)
            u = policy(torch.full((x.shape[0],), n, dtype=torch.long), x).to(torch.float64)
            match = (u[:, None, :] - acts[None]).abs().amax(-1)  # [B, A]
            dist, idx = match.min(-1)
            if bool((dist > 1e-6).any()):
                raise ValueError("the policy took an action outside system.actions")
            reg = (q.max(-1).values - q.gather(1, idx[:, None])[:, 0]) * alive
            total += reg
            per_step[k] = float(reg.mean())
            xi = torch.randn(x.shape[0], system.noise_dim, generator=generator,
                             dtype=torch.float64)
            x = system.step_euler(x, u, xi)
            alive &= system.is_safe(x) & ~system.in_target(x)
    per_start = total.reshape(S, int(paths)).mean(-1).numpy()
    se = float(total.std() / np.sqrt(total.numel())) if total.numel() > 1 else 0.0
    return per_step, per_start, se
