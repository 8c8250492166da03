"""Vectorised Monte Carlo estimate of a policy's safety probability (DESIGN sections 1, 4, 6a).

A path started at ``X_0 = x`` is *safe* iff ``X_0, X_1, ..., X_N`` all lie in the (open) safe
set ``C``: that is ``N + 1`` checks, ``X_0`` and ``X_N`` included, with ``N = n_steps``. The
estimate over ``M`` paths is the fraction of safe paths, reported with its standard error
``sqrt(p (1 - p) / M)``.

A *policy* is a callable ``policy(n_remaining, x) -> u``: ``n_remaining`` is a ``LongTensor
[B]`` holding the number of steps still to go from the state ``x [B, n]`` (``N - k`` at
``X_k``), and ``u [B, m]`` are the controls. The remaining-time argument is what a time-varying
policy needs, e.g. the greedy policy of a learned ``Q([h, x], a)`` with ``h = n * dt`` or of the
DP solution (:mod:`pirl_cli.truth.dp`).

The start states usually come from a system's evaluation sets (:mod:`pirl_cli.systems.evalsets`).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np
import torch

from pirl_cli.systems.base import System

Policy = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]
"""``policy(n_remaining: LongTensor [B], x: Tensor [B, n]) -> u: Tensor [B, m]``."""

INTEGRATORS = ("euler", "rk4")



# --------------------------------------------------------------------------------------------
# policies
# --------------------------------------------------------------------------------------------
def nominal_policy(system: System) -> Policy:
    """The system's nominal (continuous-action) controller ``u = system.nominal(x)``."""
    if not system.has_nominal:
        raise ValueError(f"system {system.name!r} has no nominal controller")

    def policy(n_remaining: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
        return system.nominal(x)

    return policy


def constant_policy(system: System, u: float | Sequence[float]) -> Policy:
    """The constant control ``u`` (a scalar for a 1-dim control, else a ``control_dim`` list)."""
    m = system.control_dim
    uu = torch.as_tensor(u, dtype=torch.float64).reshape(-1)
    if uu.numel() != m:
        raise ValueError(f"constant_policy: u must have {m} entries, got {list(uu.tolist())}")

    def policy(n_remaining: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
        return uu.to(x).expand(x.shape[0], m)

    return policy


def random_policy(system: System, generator: torch.Generator) -> Policy:
    """Uniformly random actions from ``system.actions``, drawn independently at every call."""
    acts = system.actions

    def policy(n_remaining: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
        idx = torch.randint(acts.shape[0], (x.shape[0],), generator=generator)
        return acts.to(x)[idx]

    return policy


def greedy_policy(system: System, q_fn: Callable[[torch.Tensor, torch.Tensor], torch.Tensor]
                  ) -> Policy:
    """Greedy policy of a q-function: ``u = actions[argmax_a q_fn(n_remaining, x)[:, a]]``.

    ``q_fn(n_remaining [B], x [B, n]) -> [B, A]`` (e.g. a learned ``Q([n * dt, x], .)``); ties
    go to the lowest action index. For scripts and the tests (the DP's greedy policy in
    tests/test_dp*.py): pirl's own jobs build their policies in :mod:`pirl_cli.jobs.critic`.
    """
    acts = system.actions

    def policy(n_remaining: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
        q = q_fn(n_remaining, x)
        return acts.to(x)[q.argmax(dim=-1).to(torch.long)]

    return policy


# --------------------------------------------------------------------------------------------
# simulation
# --------------------------------------------------------------------------------------------
def _noise_increment(system: System, x: torch.Tensor, u: torch.Tensor, xi: torch.Tensor
                     ) -> torch.Tensor:
    """``sqrt(dt) sigma(x, u) xi`` (generic matmul, used by the rk4 integrator)."""
    sig = system.diffusion(x, u)
    return (system.dt ** 0.5) * (sig @ xi.unsqueeze(-1)).squeeze(-1)


def _rk4_flow(system: System, policy: Policy, n_rem: torch.Tensor, x: torch.Tensor,
              u0: torch.Tensor, substeps: int) -> torch.Tensor:
    """RK4 over one ``dt`` of ``dx/dt = f(x, policy(n, x))``, the policy re-evaluated per stage."""
    h = system.dt / substeps
    f = system.drift
    for s in range(substeps):
        k1 = f(x, u0 if s == 0 else policy(n_rem, x))
        x2 = x + (0.5 * h) * k1
        k2 = f(x2, policy(n_rem, x2))
        x3 = x + (0.5 * h) * k2
        k3 = f(x3, policy(n_rem, x3))
        x4 = x + h * k3
        k4 = f(x4, policy(n_rem, x4))
        x = x + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
    return x


def safety_probability(
    system: System,
    policy: Policy,
    starts: torch.Tensor,
    n_steps: int,
    paths: int,
    *,
    integrator: str = "euler",
    substeps: int = 10,
    generator: torch.Generator,
    batch_size: int = 2**20,
    dtype: torch.dtype = torch.float64,
    progress: Callable[[int, int], None] | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Monte Carlo estimate of ``Psi^u(N dt, x)`` for every start ``x``: the probability of the
    system's problem under the policy.

    Safety: a path succeeds iff ``X_0 .. X_N`` are all in ``C`` (``N + 1`` checks,
    ``N = n_steps``; ``n_steps = 0`` gives ``p = 1[x0 in C]``). Reach-avoid: a path succeeds iff
    some ``X_k``, ``k <= N``, is in ``T`` with ``X_0 .. X_k`` in ``C`` (``X_0`` in ``T``
    succeeds at once). A path that has left ``C`` (or reached ``T``) is dropped from the
    simulation; a non-finite state counts as unsafe.

    Integrators (a named setting: compare only numbers computed with the same one):

    * ``"euler"``: one Euler--Maruyama step per ``dt``, the control ``u_k = policy(N - k, X_k)``
      held constant over the step: ``X_{k+1} = system.step_euler(X_k, u_k, xi_k)``, i.e.
      ``X_k + dt f(X_k, u_k) + sqrt(dt) sigma(X_k, u_k) xi_k``. This is the training environment.
    * ``"rk4"``: the deterministic flow ``dx/dt = f(x, policy(N - k, x))`` is integrated over
      ``[k dt, (k+1) dt]`` with ``substeps`` classical RK4 substeps, **the policy re-evaluated at
      every RK stage** (the remaining-step argument stays ``N - k`` within the step); then the
      noise increment ``sqrt(dt) sigma(X_k, u_k) xi_k`` with ``u_k = policy(N - k, X_k)`` is
      added once per ``dt``. This mimics the paper's nominal-controller map (ode45 over each
      ``dt`` with the control evaluated inside the solver, then the noise added). Only the
      states ``X_k`` at multiples of ``dt`` are checked for safety.

    Args:
        system: the controlled SDE and its safe set.
        policy: ``policy(n_remaining [B], x [B, n]) -> u [B, m]``.
        starts: start states ``[S, n]``.
        n_steps: ``N >= 0``.
        paths: paths per start ``M >= 1``.
        integrator: ``"euler"`` or ``"rk4"``.
        substeps: RK4 substeps per ``dt`` (``rk4`` only).
        generator: the torch random generator (all noise is drawn from it, so a seeded generator
            and the same arguments repeat the result exactly).
        batch_size: the number of paths simulated at once (bounds memory; start-path pairs are
            flattened, so one start's paths may span batches).
        dtype: the floating dtype of the simulation (states, noise and the policy's input):
            float64 by default, the precision of the DP it is compared with; every
            evaluation (``pirl evaluate``, ``pirl montecarlo``, ``pirl solve``'s checks,
            ``pirl reproduce``) runs at the default. float32 draws other noise (another
            stream) and is 1.0-1.5x faster (docs/systems/SYSTEMS.md).
        progress: called as ``progress(done_paths, total_paths)`` after every batch.

    Returns:
        ``(p, se)``: float64 arrays ``[S]``, the safe fraction and ``sqrt(p (1 - p) / paths)``.
    """
    if int(paths) != paths or paths < 1:
        raise ValueError(f"paths must be an integer >= 1, got {paths!r}")
    if int(n_steps) != n_steps or n_steps < 0:
        raise ValueError(f"n_steps must be an integer >= 0, got {n_steps!r}")
    if integrator not in INTEGRATORS:
        raise ValueError(f"unknown integrator {integrator!r}; allowed: {', '.join(INTEGRATORS)}")
    if int(substeps) != substeps or substeps < 1:
        raise ValueError(f"substeps must be an integer >= 1, got {substeps!r}")
    if int(batch_size) != batch_size or batch_size < 1:
        raise ValueError(f"batch_size must be an integer >= 1, got {batch_size!r}")
    paths, n_steps, substeps, batch_size = int(paths), int(n_steps), int(substeps), int(batch_size)
    starts = torch.as_tensor(starts).to(dtype)
    if starts.ndim != 2 or starts.shape[1] != system.state_dim:
        raise ValueError(
            f"starts must have shape [S, {system.state_dim}], got {list(starts.shape)}"
        )
    n_starts = int(starts.shape[0])
    total = n_starts * paths
    w, m = system.noise_dim, system.control_dim
    counts = torch.zeros(n_starts, dtype=torch.long)

    def control(n_rem: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
        u = policy(n_rem, x)
        if u.shape != (x.shape[0], m):
            raise ValueError(
                f"the policy returned shape {list(u.shape)}, expected [{x.shape[0]}, {m}]"
            )
        return u.to(x.dtype)

    reach = system.reach
    done = 0
    with torch.no_grad():
        for r0 in range(0, total, batch_size):
            r1 = min(total, r0 + batch_size)
            sidx = torch.arange(r0, r1, dtype=torch.long) // paths  # start index of each path
            x = starts[sidx]
            ok = system.is_safe(x)
            if reach:  # X_0 in T: reached at once
                hit = ok & system.in_target(x)
                counts += torch.bincount(sidx[hit], minlength=n_starts)
                ok &= ~hit
            x, sidx = x[ok], sidx[ok]
            for k in range(n_steps):
                b = x.shape[0]
                if b == 0:
                    break
                n_rem = torch.full((b,), n_steps - k, dtype=torch.long)
                xi = torch.randn(b, w, generator=generator, dtype=dtype)
                u = control(n_rem, x)
                if integrator == "euler":
                    x = system.step_euler(x, u, xi)
                else:
                    noise = _noise_increment(system, x, u, xi)
                    x = system.wrap(_rk4_flow(system, control, n_rem, x, u, substeps) + noise)
                ok = system.is_safe(x)
                if reach:
                    hit = ok & system.in_target(x)
                    if bool(hit.any()):
                        counts += torch.bincount(sidx[hit], minlength=n_starts)
                        ok &= ~hit
                if not bool(ok.all()):
                    x, sidx = x[ok], sidx[ok]
            if not reach:  # safe to the end
                counts += torch.bincount(sidx, minlength=n_starts)
            done = r1
            if progress is not None:
                progress(done, total)
    p = counts.to(torch.float64).numpy() / paths
    se = np.sqrt(p * (1.0 - p) / paths)
    return p, se
