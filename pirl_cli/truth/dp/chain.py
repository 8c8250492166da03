"""The discrete-time chain the DP solves: the mean of one step and the structure of its noise."""

from __future__ import annotations

import math

import torch

INTEGRATORS = ("euler", "rk4")


def step_means(system, x: torch.Tensor, integrator: str, substeps: int) -> torch.Tensor:
    """``m(x, a)`` for every action: ``x [b, d]`` -> ``[b, A, d]`` (float64, not wrapped).

    ``euler``: ``x + dt f(x, a)``; ``rk4``: the flow of ``dx/dt = f(x, a)`` over ``dt`` at the
    constant action by ``substeps`` classical RK4 substeps.
    """
    b, d = x.shape
    A = system.num_actions
    xs = x.to(torch.float64)[:, None, :].expand(b, A, d).reshape(b * A, d)
    us = system.actions.to(torch.float64)[None].expand(b, A, -1).reshape(b * A, -1)
    if integrator == "euler":
        m = xs + system.dt * system.drift(xs, us)
    else:
        hs = system.dt / substeps
        m = xs
        for _ in range(substeps):
            k1 = system.drift(m, us)
            k2 = system.drift(m + 0.5 * hs * k1, us)
            k3 = system.drift(m + 0.5 * hs * k2, us)
            k4 = system.drift(m + hs * k3, us)
            m = m + (hs / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
    return m.reshape(b, A, d)


def noise_std(system, nodes: torch.Tensor, tol: float = 0.0) -> list[float] | None:
    """Per-axis noise std if ``sqrt(dt) sigma`` is constant and diagonal-like, else ``None``.

    Diagonal-like: every state axis is driven by at most one noise column and every column by
    at most one axis (columns may be zero), the same matrix at every node and action.
    """
    A = system.num_actions
    x = nodes
    xs = x.repeat_interleave(A, 0)
    us = system.actions.repeat(x.shape[0], 1)
    sig = system.diffusion(xs, us).to(torch.float64)
    s0 = sig[0]
    if not bool(((sig - s0).abs() <= tol).all()):
        return None
    nz = s0 != 0
    if bool((nz.sum(1) > 1).any()) or bool((nz.sum(0) > 1).any()):
        return None
    return [float(v) * math.sqrt(system.dt) for v in s0.abs().sum(1)]


def action_noise_std(system, nodes: torch.Tensor, tol: float = 0.0
                     ) -> list[list[float]] | None:
    """Per action: the per-axis noise std if ``sqrt(dt) sigma(x, a)`` depends on the action only
    (constant over the states) and is diagonal-like for every action, else ``None``.

    This is the case of a control-dependent noise level such as interval's ``control_noise``
    (``sigma(u) = sigma sqrt(1 + c u^2)``): the exact scheme then smooths once per distinct
    noise level (:func:`~.solver.action_groups`).
    """
    A = system.num_actions
    P = nodes.shape[0]
    xs = nodes.repeat_interleave(A, 0)
    us = system.actions.repeat(P, 1)
    sig = system.diffusion(xs, us).to(torch.float64)
    sig = sig.reshape(P, A, *sig.shape[-2:])
    s0 = sig[0]  # [A, d, w]
    if not bool(((sig - s0).abs() <= tol).all()):
        return None
    nz = s0 != 0
    if bool((nz.sum(2) > 1).any()) or bool((nz.sum(1) > 1).any()):
        return None
    return [[float(v) * math.sqrt(system.dt) for v in s0[a].abs().sum(1)] for a in range(A)]


def noise_scale(system, nodes: torch.Tensor) -> list[float]:
    """Per-axis noise scale of one step for any ``sigma``: the largest row norm of
    ``sqrt(dt) sigma`` seen (for bounds), and the smallest (for grid spacing) -- as
    ``(largest, smallest)`` lists."""
    A = system.num_actions
    sig = system.diffusion(nodes.repeat_interleave(A, 0),
                           system.actions.repeat(nodes.shape[0], 1)).to(torch.float64)
    rows = sig.norm(dim=-1) * math.sqrt(system.dt)  # [P, d]
    return rows.max(0).values.tolist(), rows.min(0).values.tolist()
