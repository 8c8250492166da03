"""Where a policy loses to the optimum: the performance-difference decomposition (docs/design.md
§5).

For the discrete-time chain with ``V*_n`` the DP value and ``Q*_n(x, u) = E[V*_{n-1}(x') | x, u]``
(``V*_n = 1[x in C] max_a Q*_n``, the max over the DP's controls), telescoping along the paths of
a policy ``pi`` gives, for every start ``x``,

    Psi*(N dt, x) - Psi^pi(N dt, x)
        = E^pi[ sum_{k=0}^{N-1} 1[X_0..X_k in C] * (max_a Q*_{N-k}(X_k, a) - Q*_{N-k}(X_k, pi)) ].

Each term is the *regret* of the control the policy takes with ``N - k`` steps to go, weighted by
the chance of still being safe then (for reach-avoid: in C minus T, not yet absorbed, with
``V*`` the reach-avoid value). So the policy's optimality gap on a grid splits into one
number per step, which tells whether a learned policy loses early (large ``n``, e.g. beyond the
data horizon ``tau_D``) or late, and, mapped over start states, where.
Exact up to the DP's own discretisation error and the Monte Carlo noise of the paths.

The identity holds for any control, not only the DP's: ``Q*_n(x, u)`` is evaluated at the
control the policy actually takes. A control that is one of the DP's (matched *by value*,
``|u - a| <= 1e-6``: a DQN checkpoint's actions against a DP over ``control_levels=L``, whose
grid may or may not contain them) reads the DP's q-value of that control; any other control (a
TD3 actor's, a DQN action missing from the grid) gets ``Q*_n(x, u)`` computed at ``u``
(:func:`q_at`). A term can then be negative where the policy's control beats every control of
the DP's grid (the grid's optimum is not the continuous one); the sum still estimates the gap to
the DP's ``Psi*``.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from pirl_cli.systems.base import System
from pirl_cli.truth.dp import DPSolution
from pirl_cli.truth.dp.gaussian import eval_smoothed, gh_rule, hat_expectations
from pirl_cli.truth.dp.grid import FACE, TARGET, gather_eval, linear_part, linear_rows
from pirl_cli.truth.montecarlo import Policy

MATCH_TOL = 1e-6  # a control within this (max-norm) of one of the DP's is that control
_CHUNK = 2**15  # points per chunk of the arbitrary-control expectations


def _per_point_expectations(ax, means: torch.Tensor, s: torch.Tensor) -> torch.Tensor:
    """``[Q, n_aug]``: ``E[b_k(Y)]``, ``Y ~ N(means[q], s[q]^2)``, for every (augmented) basis
    function of ``ax`` (:func:`pirl_cli.truth.dp.gaussian.axis_expectations` with one noise level
    per point; ``s = 0`` gives the interpolant's rows)."""
    if ax.periodic:
        raise ValueError("regret at a control outside the DP's controls: a control-dependent "
                         "noise on a periodic axis is not supported")
    m = means.to(torch.float64)
    s = s.to(torch.float64)
    pos = s > 0
    ss = torch.where(pos, s, 1.0)[:, None]
    W = hat_expectations(ax.nodes, m, ss, ax.lo_end in (FACE, TARGET),
                         ax.hi_end in (FACE, TARGET))
    cols = [W]
    if ax.lo_end == TARGET:
        cols.insert(0, torch.special.ndtr((ax.lo - m[:, None]) / ss))
    if ax.hi_end == TARGET:
        cols.append(torch.special.ndtr((m[:, None] - ax.hi) / ss))
    full = torch.cat(cols, 1) if len(cols) > 1 else W
    if not bool(pos.all()):
        full = torch.where(pos[:, None], full, linear_rows(ax, m))
    return full


def q_at(sol: DPSolution, n: int, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
    """``Q*_n(x, u) = E[V*_{n-1}(x + dt f(x, u) + sqrt(dt) sigma(x, u) xi)]`` at arbitrary
    controls: ``x [B, d]``, ``u [B, m]`` -> ``[B]`` float64 (Euler chain, ``n >= 1``).

    The same expectation the DP takes over its own controls, at ``u`` instead:

    * exact scheme, noise independent of the control (one smoothing): the cached smoothed
      ``S_{n-1}`` evaluated at the mean ``m(x, u)``, exactly as :meth:`DPSolution.q_values`
      does for the DP's controls (cubic interpolation on the z grid, error <= 1.6e-5);
    * exact scheme, control-dependent noise (interval's ``control_noise``): the closed-form hat
      expectations of the node table at ``m(x, u)`` with the noise level of ``sigma(x, u)``
      per point (what ``q_values(..., exact=True)`` sums, per point);
    * Gauss--Hermite scheme: its quadrature with ``sigma(x, u)``.
    """
    system = sol._need_system()
    st = sol.settings
    if st.get("integrator", "euler") != "euler":
        raise ValueError("q_at takes Euler steps; solve with integrator=euler")
    if int(n) != n or not 1 <= n <= sol.n_steps:
        raise ValueError(f"n must be an integer in [1, {sol.n_steps}], got {n!r}")
    x = torch.as_tensor(x).to(torch.float64)
    u = torch.as_tensor(u).to(torch.float64)
    out = torch.empty(x.shape[0], dtype=torch.float64)
    axes = sol._axes()
    sqdt = math.sqrt(system.dt)
    if st["scheme"] == "gauss-hermite":
        table = sol._table(n - 1, ghost=True)
        Z, Wt = gh_rule(st["gh_order"], system.noise_dim)
        per = max(2**20 // Z.shape[0], 1)
    else:
        groups = sol._groups()
        if len(groups) == 1:
            S, gax = sol._smooth(n - 1, 0), groups[0][1]
        else:
            table = sol._table(n - 1)
        # the closed-form sums hold [b, table] intermediates: bound them to ~2^22 entries
        per = _CHUNK if len(groups) == 1 else max(2**22 // table.numel(), 16)
    for c0 in range(0, x.shape[0], per):
        xc, uc = x[c0:c0 + per], u[c0:c0 + per]
        mean = xc + system.dt * system.drift(xc, uc)  # step_means' Euler mean, not wrapped
        if st["scheme"] == "gauss-hermite":
            sig = system.diffusion(xc, uc).to(torch.float64) * sqdt  # [b, d, w]
            y = mean[:, None, :] + torch.einsum("bdw,kw->bkd", sig, Z)
            parts = [linear_part(ax, y[..., i]) for i, ax in enumerate(axes)]
            q = (gather_eval(table, parts) * Wt).sum(-1)
        elif len(groups) == 1:
            q = eval_smoothed(S, gax, mean)
        else:  # diagonal-like sigma(u) (the exact scheme's condition): per-axis std per point
            std = system.diffusion(xc, uc).to(torch.float64).abs().sum(-1) * sqdt  # [b, d]
            t = None
            for i, ax in enumerate(groups[0][1]):  # the smoothed table's axes (nodes, ends)
                full = _per_point_expectations(ax, mean[:, i], std[:, i])
                if t is None:
                    t = (full @ table.reshape(table.shape[0], -1)).reshape(
                        xc.shape[0], *table.shape[1:])
                else:
                    t = torch.einsum("bk,bk...->b...", full, t)
            q = t
        out[c0:c0 + xc.shape[0]] = q
    return out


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
        system: the system ``sol`` was solved for (Euler--Maruyama steps, the training chain);
            the DP's controls are ``sol.system.actions`` (a control grid with
            ``control_levels=L``), which need not be ``system.actions``.
        policy: ``policy(n_remaining [B], x [B, n]) -> u [B, m]``, any controls: those of the
            DP's controls (by value) read its q-values, others :func:`q_at`.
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
    dp_system = sol.system if sol.system is not None else system
    acts = dp_system.actions.to(torch.float64)  # the controls the DP maximised over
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
            q_pi = q.gather(1, idx[:, None])[:, 0]
            other = alive & ~(dist <= MATCH_TOL)  # a control the DP did not maximise over
            if bool(other.any()):
                q_pi[other] = q_at(sol, n, x[other], u[other])
            reg = torch.where(alive, q.max(-1).values - q_pi, 0.0)
            total += reg
            per_step[k] = float(reg.mean())
            xi = torch.randn(x.shape[0], system.noise_dim, generator=generator,
                             dtype=torch.float64)
            x = system.step_euler(x, u, xi)
            alive &= system.is_safe(x) & ~system.in_target(x)
    per_start = total.reshape(S, int(paths)).mean(-1).numpy()
    se = float(total.std() / np.sqrt(total.numel())) if total.numel() > 1 else 0.0
    return per_step, per_start, se
