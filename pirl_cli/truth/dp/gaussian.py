"""Expectations of the grid interpolant under the Gaussian step (the two schemes).

Scheme ``"exact"`` (``sigma`` constant and diagonal): the noise is independent per axis with
standard deviation ``s_i``, so ``E[V(m + s xi)] = S(m)``, ``S = V * N(0, diag(s^2))``. For the
piecewise-linear ``V`` the smoothing of each 1-D hat (tent) basis function -- cut off at a face,
extended constantly beyond an open end, a half-line of value 1 beyond a target face, or wrapped
around a periodic axis (the sum over the images ``2 pi m`` of the Gaussian) -- has a closed form
in the normal cdf/pdf (:func:`hat_expectations`), so ``S`` is computed exactly on a fine z grid of
means (:func:`z_grid`) by one dense matrix product per axis (:func:`smooth_table`), and
evaluated at the means by cubic Lagrange interpolation (:func:`eval_smoothed`). See
:mod:`pirl_cli.truth.dp` for the error bounds.

Scheme ``"gauss-hermite"`` (any ``sigma``): a tensor Gauss--Hermite rule of the interpolant
(:func:`gh_expect`).
"""

from __future__ import annotations

import itertools
import math

import numpy as np
import torch

from pirl_cli.truth.dp.grid import (
    FACE,
    PERIODIC,
    TARGET,
    TWO_PI,
    Axis,
    cubic_weights,
    gather_eval,
    lagrange4,
    linear_part,
    linear_rows,
    wrap,
)

R_TAIL = 8.0  # the z grid reaches this many noise std beyond the V grid
MAX_Z = 2**24  # largest z-grid table (entries) before zfactor is lowered (not below 4)
TINY = 1e-30  # smoothing weights below are dropped (so that no product is subnormal)
_SQRT_2PI = math.sqrt(2.0 * math.pi)


def _phi(x: torch.Tensor) -> torch.Tensor:
    return torch.exp(-0.5 * x * x) / _SQRT_2PI


def hat_expectations(nodes: torch.Tensor, means: torch.Tensor, s: float,
                     lo_face: bool, hi_face: bool) -> torch.Tensor:
    """``W[q, k] = E[b_k(Y)]``, ``Y ~ N(means[q], s^2)``, for the 1-D piecewise-linear basis.

    ``b_k`` is the hat function of node ``k`` (``nodes`` increasing). At the first (last) node
    the basis is cut off below (above) the node if ``lo_face`` (``hi_face``): the node lies on a
    face of ``C`` and the interpolant is 0 beyond; otherwise it is extended by the constant 1
    (constant extrapolation of the interpolant). Closed form per interval ``[a, b]``:
    ``P = Phi(beta) - Phi(alpha)``, ``E[(Y - a) 1] = (m - a) P + s (phi(alpha) - phi(beta))``.
    Returns float64 ``[Q, K]``; every row sums to ``P(Y in the kept range)``.
    """
    nodes = nodes.to(torch.float64)
    m = means.to(torch.float64)[:, None]
    al = (nodes[None, :] - m) / s  # [Q, K] standardised node positions
    cdf = torch.special.ndtr(al)
    ccdf = torch.special.ndtr(-al)
    pdf = _phi(al)
    a = al[:, :-1]
    # P(a < Y < b), computed on the side of the mean where it does not cancel
    p = torch.where(a > 0, ccdf[:, :-1] - ccdf[:, 1:], cdf[:, 1:] - cdf[:, :-1])
    h = (nodes[1:] - nodes[:-1])[None, :]
    m1 = (m - nodes[None, :-1]) * p + s * (pdf[:, :-1] - pdf[:, 1:])  # E[(Y - a) 1]
    right = m1 / h
    left = p - right
    W = torch.zeros_like(al)
    W[:, :-1] += left
    W[:, 1:] += right
    if not lo_face:
        W[:, 0] += cdf[:, 0]
    if not hi_face:
        W[:, -1] += ccdf[:, -1]
    return W


def periodic_hat_expectations(n: int, means: torch.Tensor, s: float) -> torch.Tensor:
    """``W[q, k] = E[b_k(Y)]`` for the periodic hat basis of ``n`` nodes ``-pi + 2 pi k / n``:
    the Gaussian wrapped around the circle (the sum over the images ``Y + 2 pi m``), computed on
    the unrolled nodes covering the means +- (8 s + one cell) and folded modulo ``n``. The mass
    of ``Y`` beyond the unrolled range (below ``1e-15``) is dropped."""
    h = TWO_PI / n
    m = means.to(torch.float64)
    reach = R_TAIL * s + 2.0 * h
    j0 = math.floor((float(m.min()) - reach + math.pi) / h)
    j1 = math.ceil((float(m.max()) + reach + math.pi) / h)
    j = torch.arange(j0, j1 + 1)
    nodes = -math.pi + h * j.to(torch.float64)
    Wu = hat_expectations(nodes, m, s, True, True)
    W = torch.zeros(m.shape[0], n, dtype=torch.float64)
    W.index_add_(1, torch.remainder(j, n), Wu)
    return W


def axis_expectations(ax: Axis, means: torch.Tensor) -> torch.Tensor:
    """``[Q, n_aug]``: the exact expectation of every (augmented) basis function of ``ax``."""
    if ax.periodic:
        return periodic_hat_expectations(ax.n, wrap(means), ax.s)
    W = hat_expectations(ax.nodes, means, ax.s, ax.lo_end in (FACE, TARGET),
                         ax.hi_end in (FACE, TARGET))
    cols = [W]
    m = means.to(torch.float64)
    if ax.lo_end == TARGET:  # P(Y <= lo): the half-line of value 1
        cols.insert(0, torch.special.ndtr((ax.lo - m) / ax.s)[:, None])
    if ax.hi_end == TARGET:
        cols.append(torch.special.ndtr((m - ax.hi) / ax.s)[:, None])
    return torch.cat(cols, 1) if len(cols) > 1 else W


def z_grid(box: list[list[float]], std: list[float], zfactor: float,
           periodic: list[bool] | None = None, max_z: int = MAX_Z
           ) -> tuple[list[list[float] | None], float]:
    """The z grid per axis as ``[z0, hz, nz]`` (``None`` on noiseless axes), and the zfactor.

    Lattice points ``k hz``, ``hz = s_i / zfactor`` (independent of the box, so two boxes share
    their z nodes), covering ``[lo_i - 8 s_i, hi_i + 8 s_i]``; on a periodic axis ``nz`` points
    ``-pi + k 2 pi / nz`` with ``2 pi / nz <= s_i / zfactor`` (stored with 3 ghost points). If
    the table would exceed ``2^24`` entries (3-D), ``zfactor`` is lowered (not below 4) to fit.
    """
    periodic = periodic or [False] * len(box)

    def design(zf: float) -> list[list[float] | None]:
        out = []
        for (lo, hi), s, per in zip(box, std, periodic, strict=True):
            if s <= 0:
                out.append(None)
                continue
            if per:
                nz = max(8, math.ceil(TWO_PI * zf / s))
                out.append([-math.pi, TWO_PI / nz, nz])
                continue
            hz = s / zf
            k0 = math.floor((lo - R_TAIL * s) / hz)
            k1 = max(math.ceil((hi + R_TAIL * s) / hz), k0 + 3)
            out.append([k0 * hz, hz, k1 - k0 + 1])
        return out

    grid = design(zfactor)
    sizes = [g[2] for g in grid if g is not None]
    size = math.prod(sizes) if sizes else 0
    if size > max_z:
        zfactor = max(4.0, zfactor * (max_z / size) ** (1.0 / len(sizes)))
        grid = design(zfactor)
    return grid, zfactor


def build_smoothing(ax: Axis) -> None:
    """Set ``ax.W``, the exact smoothing matrix from the augmented nodes to the z grid."""
    z = ax.z0 + ax.hz * torch.arange(ax.nz, dtype=torch.float64)
    W = axis_expectations(ax, z)
    ax.W = torch.where(W.abs() < TINY, 0.0, W).contiguous()


def _contraction_order(shape: list[int], axes: list[Axis]) -> list[int]:
    """The order of the per-axis contractions with the fewest multiply-adds (each one turns
    ``n_aug`` entries along its axis into ``nz``)."""
    todo = [i for i, ax in enumerate(axes) if ax.W is not None]
    best, best_cost = todo, math.inf
    for order in itertools.permutations(todo):
        dims, cost = list(shape), 0
        for i in order:
            cost += math.prod(dims) * axes[i].nz
            dims[i] = axes[i].nz
        if cost < best_cost:
            best, best_cost = list(order), cost
    return best


def smooth_table(table: torch.Tensor, axes: list[Axis]) -> torch.Tensor:
    """Apply the exact per-axis Gaussian smoothing (identity on noiseless axes) to an
    augmented node table: one matrix product per axis, ``[before, K_i, after] -> [before, nz_i,
    after]``, in the cheapest order. (``W`` has no entries below 1e-30, so no product of three
    can be subnormal: subnormal floats make matrix products very slow.)"""
    t = table.to(torch.float64).contiguous()
    for i in _contraction_order(list(t.shape), axes):
        W = axes[i].W
        before = math.prod(t.shape[:i])
        after = math.prod(t.shape[i + 1:])
        k = t.shape[i]
        if before == 1:
            out = W @ t.reshape(k, after)
        elif after == 1:
            out = t.reshape(before, k) @ W.T
        else:
            out = torch.matmul(W, t.reshape(before, k, after))
        t = out.reshape(*t.shape[:i], W.shape[0], *t.shape[i + 1:])
    for i, ax in enumerate(axes):
        if ax.W is None and ax.periodic:  # evaluated by the linear interpolant: the ghost node
            t = torch.cat([t, t.narrow(i, 0, 1)], dim=i)
    return t.contiguous()


def _cubic_part(ax: Axis, y: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    if ax.lo_end == PERIODIC:  # z grid: -pi - hz, -pi, ..., pi + hz (one ghost before, 2 after)
        t = (wrap(y) + math.pi) / ax.hz + 1.0
        b = (torch.floor(t) - 1.0).clamp(0.0, float(ax.zper - 1))
        return b.to(torch.long), cubic_weights(t - b)
    return lagrange4((y - ax.z0) / ax.hz, ax.nz)


def eval_smoothed(S: torch.Tensor, axes: list[Axis], means: torch.Tensor) -> torch.Tensor:
    """``S`` (from :func:`smooth_table`) at ``means [..., d]``: cubic on the z grid, the exact
    interpolant on noiseless axes."""
    parts = []
    for i, ax in enumerate(axes):
        y = means[..., i]
        parts.append(linear_part(ax, y) if ax.W is None else _cubic_part(ax, y))
    return gather_eval(S, parts)


def direct_expect(table: torch.Tensor, axes: list[Axis], means: torch.Tensor) -> torch.Tensor:
    """Exact ``E[I(x')]`` by dense closed-form hat expectations at each mean (slow, checks)."""
    shape = means.shape[:-1]
    mm = means.reshape(-1, means.shape[-1])
    out = torch.empty(mm.shape[0], dtype=torch.float64)
    step = 256
    tab = table.to(torch.float64)
    for c0 in range(0, mm.shape[0], step):
        mc = mm[c0:c0 + step]
        t = None
        for i, ax in enumerate(axes):
            full = linear_rows(ax, mc[:, i]) if ax.s <= 0 else axis_expectations(ax, mc[:, i])
            if t is None:  # first axis: one matrix product with the whole table
                t = (full @ tab.reshape(tab.shape[0], -1)).reshape(mc.shape[0], *tab.shape[1:])
            else:  # then contract the next remaining grid axis per point
                t = torch.einsum("bk,bk...->b...", full, t)
        out[c0:c0 + mc.shape[0]] = t
    return out.reshape(shape)


def gh_rule(order: int, w: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Tensor Gauss--Hermite points ``[K, w]`` and weights ``[K]`` for ``N(0, I_w)``."""
    zs, ws = np.polynomial.hermite.hermgauss(order)
    zs = torch.from_numpy(zs * math.sqrt(2.0))
    ws = torch.from_numpy(ws / math.sqrt(math.pi))
    grids = torch.meshgrid(*([zs] * w), indexing="ij")
    Z = torch.stack([g.reshape(-1) for g in grids], -1)
    Wt = torch.ones(Z.shape[0], dtype=torch.float64)
    for g in torch.meshgrid(*([ws] * w), indexing="ij"):
        Wt = Wt * g.reshape(-1)
    return Z, Wt


def gh_expect(system, table: torch.Tensor, axes: list[Axis], x: torch.Tensor,
              means: torch.Tensor, order: int) -> torch.Tensor:
    """Gauss--Hermite ``E[V(m + sqrt(dt) sigma z)]`` with ``V`` the interpolant of the
    augmented table (``augment(.., ghost=True)``: ends and periodic axes applied)."""
    Z, Wt = gh_rule(order, system.noise_dim)
    b, A, d = means.shape
    xs = x[:, None, :].expand(b, A, d)
    us = system.actions.to(torch.float64)[None].expand(b, A, -1)
    sig = system.diffusion(xs, us).to(torch.float64) * math.sqrt(system.dt)  # [b, A, d, w]
    y = means[:, :, None, :] + torch.einsum("badw,kw->bakd", sig, Z)  # [b, A, K, d]
    parts = [linear_part(ax, y[..., i]) for i, ax in enumerate(axes)]
    v = gather_eval(table, parts)  # [b, A, K]
    return (v * Wt).sum(-1)
