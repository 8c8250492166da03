"""Exact maximal safety probability of the discrete-time chain by backward DP (DESIGN section 5).

For a system with state dimension <= 3, a finite action set and a safe set ``C`` that is an
axis-aligned (possibly unbounded) box, :func:`solve` computes

    V_0 = 1[x in C],    V_{n+1}(x) = 1[x in C] * max_a E[ V_n(x') ],    V_N = Psi*(N dt, .)

for the chain ``x' = m(x, a) + sqrt(dt) sigma(x, a) xi``, ``xi ~ N(0, I)``, with the mean

* ``integrator="euler"``: ``m = x + dt f(x, a)`` (one Euler--Maruyama step, the training
  environment and :func:`pirl_cli.montecarlo.safety_probability` with ``integrator="euler"``);
* ``integrator="rk4"``: ``m = Phi_dt(x, a)``, the flow of ``dx/dt = f(x, a)`` over ``dt`` at the
  *constant* action ``a`` by ``substeps`` classical RK4 substeps, then the noise increment
  ``sqrt(dt) sigma(x, a) xi`` added once. (Monte Carlo's ``rk4`` re-evaluates a feedback policy
  at every RK stage, so for a feedback policy the two chains differ slightly within a step.)

Representation
--------------
``V_n(x) = 1[x in C] * I[g_n](x)`` where ``I`` is the piecewise-multilinear interpolant on a
tensor grid whose nodes lie *exactly on the faces of C* (so the jump of ``V_n`` to 0 at the
boundary is resolved exactly, never smeared over a cell), and ``g_n = max_a E[V_{n-1}(x')]`` is
continuous. On a grid node that lies on ``dC`` the stored value (``DPSolution.V``) is the limit
from inside ``C`` (the value there is 0: ``C`` is open). Along an axis on which ``C`` is
unbounded the grid ends at the box given (default: the hull of ``omega_D`` and ``omega_P``
stretched by 2 about its centre, ``x1 in [-3, 3]`` on ``beard``) and ``I`` is extended
*constantly* beyond it (the value on the edge of the grid); :func:`convergence_report` checks
that widening the box does not change the result.

Scheme ``"exact"`` (used when ``sigma`` is constant and diagonal, as on ``beard``)
----------------------------------------------------------------------------------
The noise is then independent per axis with standard deviation ``s_i``, so
``E[V_n(x')] = S_n(m(x, a))`` with ``S_n = V_n * N(0, diag(s^2))``, a Gaussian smoothing. For
the piecewise-linear ``V_n`` the smoothing of each 1-D hat (tent) basis function, truncated at a
face of ``C`` or extended constantly beyond the grid, has a closed form in the normal cdf/pdf,
so ``S_n`` is computed *exactly* (no quadrature, no truncation of the Gaussian) on a fine
tensor grid ``z`` of means (spacing ``s_i / zfactor``, reaching ``8 s_i`` beyond the grid, where
``S_n`` is constant along unbounded axes and 0 beyond faces of ``C`` up to ``1e-15``) as a
sequence of dense matrix products, one per axis. ``S_n`` is a Gaussian smoothing, hence
analytic: ``|d^4 S / dz_i^4| <= TV_i(V_n) max|phi'''| / s_i^4`` (``TV_i <= 2``: along a line
``V_n`` rises from 0 and falls back; ``max|phi'''| = 1.38``), and it is evaluated at the means
``m(x, a)`` by 4-point (cubic) Lagrange interpolation on ``z``, error per axis
``<= 9/384 h_z^4 max|S''''| = 9/384 * 2 * 1.38 / zfactor^4``, i.e. ``<= 1.6e-5`` at the default
``zfactor = 8`` (a worst case: ~3e-6 is seen, and doubling ``zfactor`` moves grid means by
~1e-9). A 3-D z table above ``2^24`` entries lowers ``zfactor`` (saved in the settings). An
axis without noise (``s_i = 0``) is evaluated exactly by the linear interpolant and the
indicator. The remaining discretisation error is the linear
interpolation error of ``g_n`` between nodes (``O(h^2)``), measured by :func:`convergence_report`.

Scheme ``"gauss-hermite"`` (any ``sigma``)
------------------------------------------
``E[V_n(x')] ~ sum_k w_k V_n(m + sqrt(dt) sigma(x, a) z_k)`` with a tensor Gauss--Hermite rule of
``gh_order`` points per noise dimension and ``V_n`` the interpolant times the indicator. Less
accurate near ``dC``: the rule integrates the jump of ``V_n`` at the boundary only to
``O(1/gh_order)``, i.e. errors of a few percent at states within a noise scale of ``dC``.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from .montecarlo import GRIDS, Policy, make_grid
from .systems.base import System

SCHEME_VERSION = 1
SCHEMES = ("auto", "exact", "gauss-hermite")
INTEGRATORS = ("euler", "rk4")
_R_TAIL = 8.0  # the z grid reaches this many noise std beyond the V grid
_CHUNK = 2**17  # points per chunk in evaluations
_SQRT_2PI = math.sqrt(2.0 * math.pi)
_MAX_Z = 2**24  # largest z-grid table (entries) before zfactor is lowered
_TINY = 1e-200  # values below are flushed to 0: subnormal floats make matmuls very slow


# --------------------------------------------------------------------------------------------
# the safe set as a box
# --------------------------------------------------------------------------------------------
def safe_box(system: System) -> list[list[float]]:
    """The safe set ``C`` as an open box ``prod_i (lo_i, hi_i)`` (``+-inf`` for unbounded sides).

    Uses ``system.safe_box`` if the system defines it; else finds the faces along each axis
    from a safe centre (of ``omega_D`` or ``omega_P``) by bisection on ``is_safe`` and checks on
    random points that ``is_safe`` agrees with the box. Raises ``ValueError`` if ``C`` is not a
    box (the DP needs grid nodes on ``dC``).
    """
    given = getattr(system, "safe_box", None)
    d = system.state_dim
    if given is not None:
        b = [[-math.inf if lo is None else float(lo), math.inf if hi is None else float(hi)]
             for lo, hi in given]
        if len(b) != d or any(not lo < hi for lo, hi in b):
            raise ValueError(f"system.safe_box must be {d} pairs [lo, hi] with lo < hi")
        return b
    centre = None
    for dom in (system.omega_D, system.omega_P):
        c = 0.5 * (dom.lo + dom.hi)
        if bool(system.is_safe(c[None])[0]):
            centre = c
            break
    if centre is None:
        raise ValueError("dp: the centres of omega_D and omega_P are unsafe; set system.safe_box")
    bounds = []
    for i in range(d):
        scale = max(1.0, float(system.omega_P.hi[i] - system.omega_P.lo[i]))
        side = []
        for sgn in (-1.0, 1.0):
            e = torch.zeros(d, dtype=torch.float64)
            e[i] = sgn

            def safe_at(t: float, e=e) -> bool:
                return bool(system.is_safe((centre + t * e)[None])[0])

            t_safe, t_bad = 0.0, None
            for k in range(45):
                t = scale * 2.0 ** (k - 6)
                if not safe_at(t):
                    t_bad = t
                    break
                t_safe = t
            if t_bad is None:
                side.append(sgn * math.inf)
                continue
            for _ in range(200):
                mid = 0.5 * (t_safe + t_bad)
                if mid in (t_safe, t_bad):
                    break
                if safe_at(mid):
                    t_safe = mid
                else:
                    t_bad = mid
            face = float(centre[i]) + sgn * t_bad
            side.append(float(f"{face:.12g}"))  # 0.9999999999999999 -> 1.0
        bounds.append(side)
    # verify: is_safe must agree with the open box away from its faces
    gen = torch.Generator().manual_seed(12345)
    lo = torch.tensor([b[0] for b in bounds], dtype=torch.float64)
    hi = torch.tensor([b[1] for b in bounds], dtype=torch.float64)
    plo, phi = system.omega_P.lo, system.omega_P.hi
    width = torch.maximum(phi - plo, torch.ones_like(plo))
    tlo = torch.where(torch.isfinite(lo), lo - 0.25 * (hi - lo).clamp(max=1e6), plo - 2 * width)
    thi = torch.where(torch.isfinite(hi), hi + 0.25 * (hi - lo).clamp(max=1e6), phi + 2 * width)
    tlo = torch.where(torch.isfinite(tlo), tlo, plo - 2 * width)
    thi = torch.where(torch.isfinite(thi), thi, phi + 2 * width)
    x = tlo + torch.rand(8192, d, generator=gen, dtype=torch.float64) * (thi - tlo)
    inside = ((x > lo) & (x < hi)).all(-1)
    near = (((x - lo).abs() < 1e-9) | ((x - hi).abs() < 1e-9)).any(-1)
    bad = (system.is_safe(x) != inside) & ~near
    if bool(bad.any()):
        raise ValueError(
            f"dp: the safe set of {system.name!r} is not an axis-aligned box (found faces "
            f"{bounds}); set system.safe_box or use Monte Carlo only"
        )
    return bounds


# --------------------------------------------------------------------------------------------
# 1-D closed forms
# --------------------------------------------------------------------------------------------
def _ndtr(x: torch.Tensor) -> torch.Tensor:
    return torch.special.ndtr(x)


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
    cdf = _ndtr(al)
    ccdf = _ndtr(-al)
    pdf = _phi(al)
    a, _b = al[:, :-1], al[:, 1:]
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


def _lagrange4(t: torch.Tensor, n: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Cubic Lagrange weights on integer nodes ``0..n-1`` at ``t`` (clamped into ``[0, n-1]``)."""
    t = t.clamp(0.0, float(n - 1))
    b = (torch.floor(t) - 1.0).clamp(0.0, float(n - 4))
    u = t - b
    w = torch.stack((
        -(u - 1.0) * (u - 2.0) * (u - 3.0) / 6.0,
        u * (u - 2.0) * (u - 3.0) / 2.0,
        -u * (u - 1.0) * (u - 3.0) / 2.0,
        u * (u - 1.0) * (u - 2.0) / 6.0,
    ), dim=-1)
    return b.to(torch.long), w


def _linear2(t: torch.Tensor, n: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Linear weights on integer nodes ``0..n-1`` at ``t`` (constant beyond the ends)."""
    t = t.clamp(0.0, float(n - 1))
    b = torch.floor(t).clamp(0.0, float(max(n - 2, 0)))
    u = t - b
    if n == 1:
        return b.to(torch.long), torch.ones_like(t)[..., None]
    return b.to(torch.long), torch.stack((1.0 - u, u), dim=-1)


# --------------------------------------------------------------------------------------------
# grid axes
# --------------------------------------------------------------------------------------------
@dataclass
class _Axis:
    nodes: torch.Tensor  # V-grid nodes (uniform, float64)
    lo: float
    hi: float
    lo_face: bool  # the lower end lies on a face of C (V = 0 beyond) -- else constant extension
    hi_face: bool
    s: float = 0.0  # per-step noise std along this axis (exact scheme)
    z0: float = 0.0  # z grid (exact scheme, s > 0)
    hz: float = 1.0
    nz: int = 0
    W: torch.Tensor | None = None  # [nz, K] smoothing matrix

    @property
    def n(self) -> int:
        return int(self.nodes.shape[0])

    @property
    def h(self) -> float:
        return (self.hi - self.lo) / max(self.n - 1, 1)

    def inside(self, y: torch.Tensor) -> torch.Tensor:
        ok = torch.ones_like(y, dtype=torch.bool)
        if self.lo_face:
            ok &= y > self.lo
        if self.hi_face:
            ok &= y < self.hi
        return ok


def _linear_weights(ax: _Axis, y: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Interpolant weights of ``V`` along an axis (the indicator of ``C`` included)."""
    b, w = _linear2((y - ax.lo) / ax.h if ax.n > 1 else torch.zeros_like(y), ax.n)
    return b, w * ax.inside(y)[..., None].to(w.dtype)


def _gather_eval(table: torch.Tensor, parts: list[tuple[torch.Tensor, torch.Tensor]]
                 ) -> torch.Tensor:
    """``sum_k prod_i w_i[., k_i] table[b_1 + k_1, ..., b_d + k_d]`` for per-axis (b, w)."""
    d = len(parts)
    strides = [1] * d
    for i in range(d - 2, -1, -1):
        strides[i] = strides[i + 1] * table.shape[i + 1]
    flat = table.reshape(-1)
    shape = parts[0][0].shape
    base = parts[0][0] * strides[0]
    off = torch.arange(parts[0][1].shape[-1]) * strides[0]
    wt = parts[0][1]
    for i in range(1, d):
        b, w = parts[i]
        base = base + b * strides[i]
        off = (off[:, None] + torch.arange(w.shape[-1]) * strides[i]).reshape(-1)
        wt = (wt[..., :, None] * w[..., None, :]).reshape(*shape, -1)
    vals = flat[base[..., None] + off]
    return (vals * wt).sum(-1)


# --------------------------------------------------------------------------------------------
# the solution
# --------------------------------------------------------------------------------------------
@dataclass
class DPSolution:
    """Result of :func:`solve`.

    Attributes:
        axes: the grid node coordinates per state axis (``axes[i]`` float64 arrays).
        V: ``[N+1, *grid]`` node values of the interpolant of ``V_n`` (``n = 0..N``); on nodes
            lying on ``dC`` the limit from inside ``C`` (the value itself is 0 there).
        greedy: ``[N, *grid]`` greedy action indices; ``greedy[n-1]`` is the action maximising
            ``E[V_{n-1}(x')]`` with ``n`` steps to go.
        settings: plain-data description (system, dt, integrator, resolution, box, scheme, ...).
        system: the system (``None`` for a loaded solution without one: then only
            :meth:`value` and :meth:`grid_mean` work).
    """

    axes: list[np.ndarray]
    V: np.ndarray
    greedy: np.ndarray
    settings: dict
    system: System | None = None
    _ax: list[_Axis] = field(default_factory=list, repr=False)
    _smoothed: dict = field(default_factory=dict, repr=False)

    @property
    def n_steps(self) -> int:
        return int(self.V.shape[0] - 1)

    # --- evaluation --------------------------------------------------------------------------
    def _axes(self) -> list[_Axis]:
        if not self._ax:
            self._ax = _build_axes(self.settings, self.axes)
        return self._ax

    def value(self, n: int, x: torch.Tensor) -> torch.Tensor:
        """``V_n(x)`` (the interpolant, 0 outside ``C``): ``x [B, d]`` -> ``[B]`` (x's dtype)."""
        self._check_n(n, 0)
        x = torch.as_tensor(x)
        dt = x.dtype if x.is_floating_point() else torch.float64
        xx = x.to(torch.float64).reshape(-1, len(self.axes))
        table = torch.from_numpy(np.ascontiguousarray(self.V[n]))
        out = torch.empty(xx.shape[0], dtype=torch.float64)
        for c0 in range(0, xx.shape[0], _CHUNK):
            xc = xx[c0:c0 + _CHUNK]
            parts = [_linear_weights(ax, xc[:, i]) for i, ax in enumerate(self._axes())]
            out[c0:c0 + _CHUNK] = _gather_eval(table, parts)
        return out.to(dt)

    def _check_n(self, n: int, lo: int) -> None:
        if int(n) != n or not lo <= n <= self.n_steps:
            raise ValueError(f"n must be an integer in [{lo}, {self.n_steps}], got {n!r}")

    def _need_system(self) -> System:
        if self.system is None:
            raise ValueError("this DP solution has no system; load_solution(path, system=...)")
        return self.system

    def _smooth(self, n: int) -> torch.Tensor:
        """``S_n`` on the z grid (exact scheme), cached."""
        if n not in self._smoothed:
            self._smoothed[n] = _smooth_table(torch.from_numpy(self.V[n]), self._axes())
        return self._smoothed[n]

    def q_values(self, n: int, x: torch.Tensor, exact: bool = False) -> torch.Tensor:
        """``E[V_{n-1}(x') | x, a]`` for every action: ``x [B, d]`` -> ``[B, A]``, ``n >= 1``.

        Computed on the fly at arbitrary ``x`` (not a node lookup): the exact scheme evaluates
        the exactly smoothed ``S_{n-1}`` at the means by cubic interpolation on its fine grid
        (error <= 1.6e-5 worst case, ~3e-6 seen); ``exact=True`` instead sums the closed-form
        hat expectations over all nodes (slow; for checks). The Gauss--Hermite scheme applies
        its quadrature. At grid nodes ``V_n = 1[x in C] max_a q_values(n, x)``; between nodes
        ``V_n`` is the interpolant.
        """
        self._check_n(n, 1)
        system = self._need_system()
        x = torch.as_tensor(x)
        dt = x.dtype if x.is_floating_point() else torch.float64
        xx = x.to(torch.float64).reshape(-1, len(self.axes))
        axes = self._axes()
        s = self.settings
        A = system.num_actions
        out = torch.empty(xx.shape[0], A, dtype=torch.float64)
        table = torch.from_numpy(np.ascontiguousarray(self.V[n - 1]))
        if s["scheme"] == "gauss-hermite":
            per = max(2**20 // (A * s["gh_order"] ** system.noise_dim), 1)
        else:
            per = max((1024 if exact else _CHUNK) // A, 1)
        for c0 in range(0, xx.shape[0], per):
            xc = xx[c0:c0 + per]
            means = _means(system, xc, s["integrator"], s["substeps"])  # [b, A, d]
            if s["scheme"] == "gauss-hermite":
                q = _gh_expect(system, table, axes, xc, means, s["gh_order"])
            elif exact:
                q = _direct_expect(table, axes, means)
            else:
                q = _eval_smoothed(self._smooth(n - 1), axes, means)
            out[c0:c0 + xc.shape[0]] = q
        return out.to(dt)

    def policy(self) -> Policy:
        """Greedy policy on :meth:`q_values` with ``n`` steps to go (action 0 at ``n = 0``)."""
        system = self._need_system()
        acts = system.actions
        n_max = self.n_steps

        def pol(n_remaining: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
            n_rem = torch.as_tensor(n_remaining).reshape(-1)
            idx = torch.zeros(x.shape[0], dtype=torch.long)
            for n in torch.unique(n_rem).tolist():
                if n > n_max or n < 0:
                    raise ValueError(f"DP policy: n_remaining {n} outside [0, {n_max}]")
                if n == 0:
                    continue
                sel = n_rem == n
                idx[sel] = self.q_values(int(n), x[sel]).argmax(-1)
            return acts.to(x.dtype)[idx]

        return pol

    def _grid(self, name: str):
        if len(self.axes) != 2:
            raise ValueError(f"the named grids are 2-D; this solution is {len(self.axes)}-D")
        return make_grid(name)

    def grid_mean(self, name: str, n: int | None = None) -> float:
        """Mean of ``V_n`` (default ``n = N``) over a named grid of :data:`GRIDS`."""
        _, _, starts = self._grid(name)
        return float(self.value(self.n_steps if n is None else n, starts).mean())

    def grid_values(self, name: str, n: int | None = None) -> np.ndarray:
        """``V_n`` on a named grid as ``[len(x2), len(x1)]`` (see :func:`montecarlo.to_grid`)."""
        x1, x2, starts = self._grid(name)
        v = self.value(self.n_steps if n is None else n, starts)
        return v.numpy().reshape(len(x2), len(x1))


# --------------------------------------------------------------------------------------------
# building blocks
# --------------------------------------------------------------------------------------------
def _noise_std(system: System, nodes: torch.Tensor, tol: float = 0.0) -> list[float] | None:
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


def _build_axes(settings: dict, axes_np: list[np.ndarray]) -> list[_Axis]:
    out = []
    sb = settings["safe_box"]
    for i, nodes in enumerate(axes_np):
        lo_s = -math.inf if sb[i][0] is None else sb[i][0]
        hi_s = math.inf if sb[i][1] is None else sb[i][1]
        ax = _Axis(torch.from_numpy(np.asarray(nodes, dtype=np.float64)), float(nodes[0]),
                   float(nodes[-1]), lo_face=float(nodes[0]) == lo_s,
                   hi_face=float(nodes[-1]) == hi_s)
        if settings["scheme"] == "exact":
            s = float(settings["noise_std"][i])
            ax.s = s
            if s > 0:
                z0, hz, nz = settings["z_grid"][i]
                ax.z0, ax.hz, ax.nz = float(z0), float(hz), int(nz)
                z = ax.z0 + ax.hz * torch.arange(ax.nz, dtype=torch.float64)
                W = hat_expectations(ax.nodes, z, s, ax.lo_face, ax.hi_face)
                ax.W = torch.where(W.abs() < _TINY, 0.0, W)  # no subnormals (slow matmuls)
        out.append(ax)
    return out


def _smooth_table(table: torch.Tensor, axes: list[_Axis]) -> torch.Tensor:
    """Apply the exact per-axis Gaussian smoothing (identity on noiseless axes)."""
    t = table.to(torch.float64)
    for i, ax in enumerate(axes):
        if ax.W is None:
            continue
        t = torch.movedim(torch.tensordot(ax.W, t, dims=([1], [i])), 0, i)
        t = torch.where(t.abs() < _TINY, 0.0, t)
    return t.contiguous()


def _eval_smoothed(S: torch.Tensor, axes: list[_Axis], means: torch.Tensor) -> torch.Tensor:
    parts = []
    for i, ax in enumerate(axes):
        y = means[..., i]
        if ax.W is None:  # noiseless axis: exact linear interpolant and indicator
            parts.append(_linear_weights(ax, y))
        else:
            parts.append(_lagrange4((y - ax.z0) / ax.hz, ax.nz))
    return _gather_eval(S, parts)


def _direct_expect(table: torch.Tensor, axes: list[_Axis], means: torch.Tensor) -> torch.Tensor:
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
            if ax.W is None:
                b, w = _linear_weights(ax, mc[:, i])
                full = torch.zeros(mc.shape[0], ax.n, dtype=torch.float64)
                full.scatter_add_(1, b[:, None] + torch.arange(w.shape[1]), w)
            else:
                full = hat_expectations(ax.nodes, mc[:, i], ax.s, ax.lo_face, ax.hi_face)
            if t is None:  # first axis: one matrix product with the whole table
                t = (full @ tab.reshape(tab.shape[0], -1)).reshape(mc.shape[0], *tab.shape[1:])
            else:  # then contract the next remaining grid axis per point
                t = torch.einsum("bk,bk...->b...", full, t)
        out[c0:c0 + mc.shape[0]] = t
    return out.reshape(shape)


def _gh_expect(system: System, table: torch.Tensor, axes: list[_Axis], x: torch.Tensor,
               means: torch.Tensor, order: int) -> torch.Tensor:
    """Gauss--Hermite ``E[V(m + sqrt(dt) sigma z)]`` with ``V`` the interpolant x indicator."""
    zs, ws = np.polynomial.hermite.hermgauss(order)
    zs = torch.from_numpy(zs * math.sqrt(2.0))
    ws = torch.from_numpy(ws / math.sqrt(math.pi))
    w = system.noise_dim
    grids = torch.meshgrid(*([zs] * w), indexing="ij")
    Z = torch.stack([g.reshape(-1) for g in grids], -1)  # [K, w]
    Wt = torch.ones(Z.shape[0], dtype=torch.float64)
    for g in torch.meshgrid(*([ws] * w), indexing="ij"):
        Wt = Wt * g.reshape(-1)
    b, A, d = means.shape
    xs = x[:, None, :].expand(b, A, d)
    us = system.actions.to(torch.float64)[None].expand(b, A, -1)
    sig = system.diffusion(xs, us).to(torch.float64) * math.sqrt(system.dt)  # [b, A, d, w]
    y = means[:, :, None, :] + torch.einsum("badw,kw->bakd", sig, Z)  # [b, A, K, d]
    parts = [_linear_weights(ax, y[..., i]) for i, ax in enumerate(axes)]
    v = _gather_eval(table, parts)  # [b, A, K]
    return (v * Wt).sum(-1)


def _means(system: System, x: torch.Tensor, integrator: str, substeps: int) -> torch.Tensor:
    """``m(x, a)`` for every action: ``x [b, d]`` -> ``[b, A, d]`` (float64)."""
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


def default_box(system: System, sbox: list[list[float]]) -> list[list[float]]:
    """Grid box: the faces of ``C`` where bounded, else the hull of omega_D, omega_P x 2."""
    out = []
    for i, (lo, hi) in enumerate(sbox):
        hl = min(float(system.omega_D.lo[i]), float(system.omega_P.lo[i]))
        hh = max(float(system.omega_D.hi[i]), float(system.omega_P.hi[i]))
        c, r = 0.5 * (hl + hh), max(hh - hl, 1e-6)
        out.append([lo if math.isfinite(lo) else c - r, hi if math.isfinite(hi) else c + r])
    return out


def _nice_floor(v: float) -> float:
    """The largest ``{1, 2, 2.5, 5} x 10^k`` not above ``v``."""
    e = math.floor(math.log10(v))
    for m in (5.0, 2.5, 2.0, 1.0):
        if m * 10.0**e <= v * (1 + 1e-12):
            return m * 10.0**e
    return 10.0 ** (e - 1) * 5.0


def default_resolution(box: list[list[float]], faces: list[bool],
                       noise_std: list[float] | None, divisor: float = 12.0) -> list[int]:
    """Default node counts: spacing ``s_i / 12`` on axes with faces of ``C``, ``s_i / 6`` else.

    ``s_i`` is the per-step noise std along the axis (the smallest positive one if the axis is
    noiseless), the spacing rounded down to a 1-2-2.5-5 number. The value varies fastest
    across the faces of ``C`` (on the scale of ``s``), hence the finer spacing there. On
    ``beard`` (``s = 0.0632``): spacing 0.01 in ``x1 in [-3, 3]`` and 0.005 in ``x2 in [-1, 1]``,
    i.e. ``[601, 401]`` nodes; :func:`convergence_report` gives the error. The Gauss--Hermite
    scheme uses ``divisor = 4`` (``s / 4`` and ``s / 2``): its error near ``dC`` is set by the
    quadrature, and it costs ``gh_order^w`` evaluations per node.
    """
    pos = [s for s in (noise_std or []) if s > 0]
    fallback = min(pos) if pos else min(hi - lo for lo, hi in box) / 20.0
    res = []
    for i, (lo, hi) in enumerate(box):
        s = noise_std[i] if noise_std and noise_std[i] > 0 else fallback
        h = _nice_floor(s / (divisor if faces[i] else divisor / 2))
        res.append(max(int(round((hi - lo) / h)) + 1, 3))
    return res


def _resolve(system: System, n_steps: int, integrator: str, resolution, box, scheme: str,
             substeps: int, zfactor: float, gh_order: int) -> dict:
    """Validate the arguments and return the full settings dict."""
    d = system.state_dim
    if not 1 <= d <= 3:
        raise ValueError(f"dp.solve supports state dimension 1..3, the system has {d}")
    if int(n_steps) != n_steps or n_steps < 0:
        raise ValueError(f"n_steps must be an integer >= 0, got {n_steps!r}")
    if integrator not in INTEGRATORS:
        raise ValueError(f"unknown integrator {integrator!r}; allowed: {', '.join(INTEGRATORS)}")
    if scheme not in SCHEMES:
        raise ValueError(f"unknown scheme {scheme!r}; allowed: {', '.join(SCHEMES)}")
    if int(substeps) != substeps or substeps < 1:
        raise ValueError(f"substeps must be an integer >= 1, got {substeps!r}")
    if not zfactor >= 4:
        raise ValueError(f"zfactor must be >= 4, got {zfactor!r}")
    if int(gh_order) != gh_order or gh_order < 1:
        raise ValueError(f"gh_order must be an integer >= 1, got {gh_order!r}")
    sbox = safe_box(system)
    if box is None:
        gbox = default_box(system, sbox)
    else:
        b = [[float(lo), float(hi)] for lo, hi in box]
        if len(b) != d:
            raise ValueError(f"box must have {d} [lo, hi] pairs, got {box!r}")
        gbox = []
        for i, ((lo, hi), (slo, shi)) in enumerate(zip(b, sbox, strict=True)):
            if not lo < hi:
                raise ValueError(f"box side {i} is empty: {[lo, hi]}; need lo < hi")
            if (math.isfinite(slo) and lo > slo) or (math.isfinite(shi) and hi < shi):
                raise ValueError(
                    f"box side {i} {[lo, hi]} must cover the safe set's faces {[slo, shi]}"
                )
            gbox.append([max(lo, slo), min(hi, shi)])
    # noise structure (probe on a coarse grid of the box)
    probe = torch.stack(torch.meshgrid(
        *[torch.linspace(lo, hi, 7, dtype=torch.float64) for lo, hi in gbox], indexing="ij"
    ), -1).reshape(-1, d)
    std = _noise_std(system, probe)
    if scheme == "auto":
        scheme = "exact" if std is not None else "gauss-hermite"
    elif scheme == "exact" and std is None:
        raise ValueError("scheme 'exact' needs a constant diagonal sigma; use 'gauss-hermite'")
    if resolution is None:
        faces = [math.isfinite(a) or math.isfinite(b) for a, b in sbox]
        if scheme == "exact":
            res = default_resolution(gbox, faces, std)
        else:  # noise scale per axis: the smallest row norm of sqrt(dt) sigma seen
            A = system.num_actions
            sig = system.diffusion(probe.repeat_interleave(A, 0),
                                   system.actions.repeat(probe.shape[0], 1)).to(torch.float64)
            scale = (sig.norm(dim=-1).min(0).values * math.sqrt(system.dt)).tolist()
            res = default_resolution(gbox, faces, scale, divisor=4.0)
    else:
        res = [resolution] * d if np.ndim(resolution) == 0 else list(resolution)
        if len(res) != d or any(int(r) != r or r < 2 for r in res):
            raise ValueError(f"resolution must be an int >= 2 or {d} of them, got {resolution!r}")
        res = [int(r) for r in res]
    z_grid = None
    if scheme == "exact":
        z_grid, zfactor = _z_grid(gbox, std, float(zfactor))
    return {
        "system": system.describe(),
        "dt": system.dt,
        "n_steps": int(n_steps),
        "integrator": integrator,
        "substeps": int(substeps),
        "resolution": res,
        "box": gbox,
        "safe_box": [[v if math.isfinite(v) else None for v in side] for side in sbox],
        "scheme": scheme,
        "scheme_version": SCHEME_VERSION,
        "noise_std": std if scheme == "exact" else None,
        "zfactor": float(zfactor) if scheme == "exact" else None,
        "z_grid": z_grid,
        "gh_order": int(gh_order) if scheme == "gauss-hermite" else None,
    }


def _z_grid(box: list[list[float]], std: list[float], zfactor: float
            ) -> tuple[list[list[float] | None], float]:
    """The z grid per axis as ``[z0, hz, nz]`` (``None`` on noiseless axes), and the zfactor.

    Lattice points ``k hz``, ``hz = s_i / zfactor`` (independent of the box, so two boxes share
    their z nodes), covering ``[lo_i - 8 s_i, hi_i + 8 s_i]``. If the table would exceed
    ``2^24`` entries (3-D), ``zfactor`` is lowered (not below 4) to fit.
    """
    def design(zf: float) -> list[list[float] | None]:
        out = []
        for (lo, hi), s in zip(box, std, strict=True):
            if s <= 0:
                out.append(None)
                continue
            hz = s / zf
            k0 = math.floor((lo - _R_TAIL * s) / hz)
            k1 = max(math.ceil((hi + _R_TAIL * s) / hz), k0 + 3)
            out.append([k0 * hz, hz, k1 - k0 + 1])
        return out

    grid = design(zfactor)
    sizes = [g[2] for g in grid if g is not None]
    size = math.prod(sizes) if sizes else 0
    if size > _MAX_Z:
        zfactor = max(4.0, zfactor * (_MAX_Z / size) ** (1.0 / len(sizes)))
        grid = design(zfactor)
    return grid, zfactor


# --------------------------------------------------------------------------------------------
# solve
# --------------------------------------------------------------------------------------------
def solve(
    system: System,
    n_steps: int,
    *,
    integrator: str = "euler",
    resolution: int | Sequence[int] | None = None,
    box: Sequence[Sequence[float]] | None = None,
    scheme: str = "auto",
    substeps: int = 10,
    zfactor: float = 8.0,
    gh_order: int = 16,
    progress: Callable[[int, int], None] | None = None,
) -> DPSolution:
    """Backward DP for ``V_0 .. V_N`` (see the module docstring for the scheme).

    Args:
        system: a system with state dimension <= 3 and a box-shaped safe set.
        n_steps: ``N``; ``V_N = Psi*(N dt, .)`` of the discrete-time chain.
        integrator: ``"euler"`` or ``"rk4"`` (the mean of one step; see the module docstring).
        resolution: grid nodes per axis (an int for all axes, or one per axis). Default: spacing
            ``s / 12`` across faces of ``C`` and ``s / 6`` along unbounded axes, ``s`` the per-step
            noise std (``[601, 401]`` on ``beard``); see :func:`default_resolution`.
        box: the grid box ``[[lo, hi], ...]``; sides where ``C`` is bounded are cut to its faces
            (a box side inside ``C`` is an error). Default: see :func:`default_box`.
        scheme: ``"exact"``, ``"gauss-hermite"`` or ``"auto"`` (exact when sigma allows).
        substeps: RK4 substeps per ``dt`` (``rk4`` only).
        zfactor: z-grid points per noise std (exact scheme).
        gh_order: Gauss--Hermite points per noise dimension (gauss-hermite scheme).
        progress: called as ``progress(n, N)`` after each backward step.
    """
    t0 = time.perf_counter()
    st = _resolve(system, n_steps, integrator, resolution, box, scheme, substeps, zfactor,
                  gh_order)
    axes_np = [np.linspace(lo, hi, r) for (lo, hi), r in zip(st["box"], st["resolution"],
                                                               strict=True)]
    axes = _build_axes(st, axes_np)
    d = len(axes)
    grid_shape = tuple(ax.n for ax in axes)
    nodes = torch.stack(torch.meshgrid(*[ax.nodes for ax in axes], indexing="ij"), -1)
    nodes = nodes.reshape(-1, d)
    A = system.num_actions
    N = st["n_steps"]
    means = torch.cat([
        _means(system, nodes[c0:c0 + _CHUNK], integrator, st["substeps"])
        for c0 in range(0, nodes.shape[0], _CHUNK)
    ])  # [Q, A, d]
    V = np.empty((N + 1, *grid_shape), dtype=np.float64)
    greedy = np.empty((N, *grid_shape), dtype=np.int16 if A < 2**15 else np.int64)
    g = torch.ones(grid_shape, dtype=torch.float64)  # V_0 = 1[C]: the interpolant of 1
    V[0] = g.numpy()
    if st["scheme"] == "exact":
        per_chunk = max(_CHUNK // A, 1)
    else:  # Gauss--Hermite: A * gh_order^w evaluation points per node
        per_chunk = max(2**20 // (A * st["gh_order"] ** system.noise_dim), 1)
    for n in range(1, N + 1):
        if st["scheme"] == "exact":
            S = _smooth_table(g, axes)
        q = torch.empty(nodes.shape[0], A, dtype=torch.float64)
        for c0 in range(0, nodes.shape[0], per_chunk):
            mc = means[c0:c0 + per_chunk]
            if st["scheme"] == "exact":
                q[c0:c0 + per_chunk] = _eval_smoothed(S, axes, mc)
            else:
                q[c0:c0 + per_chunk] = _gh_expect(system, g, axes, nodes[c0:c0 + per_chunk],
                                                  mc, st["gh_order"])
        best, arg = q.max(-1)
        g = best.clamp(0.0, 1.0).reshape(grid_shape)
        V[n] = g.numpy()
        greedy[n - 1] = arg.reshape(grid_shape).numpy()
        if progress is not None:
            progress(n, N)
    st["solve_seconds"] = time.perf_counter() - t0
    return DPSolution(axes=axes_np, V=V, greedy=greedy, settings=st, system=system, _ax=axes)


# --------------------------------------------------------------------------------------------
# convergence
# --------------------------------------------------------------------------------------------
def _compare(a: DPSolution, b: DPSolution) -> dict:
    out = {}
    for name in GRIDS:
        va, vb = a.grid_values(name), b.grid_values(name)
        diff = np.abs(va - vb)
        out[name] = {
            "max_abs_change": float(diff.max()),
            "mean_abs_change": float(diff.mean()),
            "grid_mean": float(vb.mean()),
            "grid_mean_change": float(vb.mean() - va.mean()),
        }
    return out


def convergence_report(
    system: System,
    n_steps: int,
    *,
    integrator: str = "euler",
    resolution: int | Sequence[int] | None = None,
    box: Sequence[Sequence[float]] | None = None,
    scheme: str = "auto",
    progress: Callable[[str], None] | None = None,
    **kwargs,
) -> dict:
    """Solve at the chosen settings and at refined ones; report the change of ``V_N``.

    Variants: ``"half_spacing"`` (``2 n - 1`` nodes per axis), ``"wide_box"`` (each unbounded
    side of the box pushed out by a quarter of its width, same spacing), ``"fine_quadrature"``
    (``zfactor`` doubled, or ``gh_order`` doubled). For each, on the paper100 and eval10
    grids: max and mean absolute change of ``V_N`` and the change of the grid mean.
    """
    base = solve(system, n_steps, integrator=integrator, resolution=resolution, box=box,
                 scheme=scheme, **kwargs)
    st = base.settings
    report = {
        "settings": {k: v for k, v in st.items() if k != "system"},
        "base": {
            "solve_seconds": st["solve_seconds"],
            **{name: {"grid_mean": base.grid_mean(name)} for name in GRIDS},
        },
    }
    if progress:
        progress("base")
    variants = {"half_spacing": dict(resolution=[2 * r - 1 for r in st["resolution"]],
                                     box=st["box"])}
    wide, res_wide = [], []
    for (lo, hi), r, sb in zip(st["box"], st["resolution"], st["safe_box"], strict=True):
        h = (hi - lo) / (r - 1)
        k = int(round(0.25 * (hi - lo) / h))
        nlo = lo if sb[0] is not None else lo - k * h
        nhi = hi if sb[1] is not None else hi + k * h
        wide.append([nlo, nhi])
        res_wide.append(r + (0 if sb[0] is not None else k) + (0 if sb[1] is not None else k))
    if wide != st["box"]:
        variants["wide_box"] = dict(resolution=res_wide, box=wide)
    kw = dict(kwargs)
    if st["scheme"] == "exact":
        kw["zfactor"] = 2 * st["zfactor"]
    else:
        kw["gh_order"] = 2 * st["gh_order"]
    variants["fine_quadrature"] = dict(resolution=st["resolution"], box=st["box"], **kw)
    for name, v in variants.items():
        extra = {**kwargs, **v}
        sol = solve(system, n_steps, integrator=integrator, scheme=st["scheme"], **extra)
        report[name] = {
            "resolution": sol.settings["resolution"],
            "box": sol.settings["box"],
            "solve_seconds": sol.settings["solve_seconds"],
            **_compare(base, sol),
        }
        if progress:
            progress(name)
    return report


# --------------------------------------------------------------------------------------------
# storage and caching
# --------------------------------------------------------------------------------------------
def settings_key(settings: dict) -> str:
    """Hash of everything that determines a solution (system, N, integrator, grid, scheme)."""
    keep = {k: v for k, v in settings.items() if k != "solve_seconds"}
    blob = json.dumps(keep, sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(blob.encode()).hexdigest()[:20]


def save_solution(path: str | os.PathLike, sol: DPSolution) -> Path:
    """Write ``sol`` to HDF5 atomically (a unique temporary file, fsync, ``os.replace``), so
    that processes solving the same settings at once cannot corrupt a shared cache file."""
    from .storage import atomic_h5

    path = Path(path)
    with atomic_h5(path) as f:
        f.attrs["settings"] = json.dumps(sol.settings, sort_keys=True)
        f.attrs["format"] = "pirl-dp-solution"
        f.attrs["doc"] = ("V[n]: node values of the interpolant of V_n, n = 0..N (limit from "
                          "inside C on nodes on dC); greedy[n-1]: greedy action index with n "
                          "steps to go; axis_i: grid nodes")
        f.create_dataset("V", data=sol.V, compression="gzip", track_times=False)
        f.create_dataset("greedy", data=sol.greedy, compression="gzip", track_times=False)
        for i, a in enumerate(sol.axes):
            f.create_dataset(f"axis_{i}", data=np.asarray(a), track_times=False)
    return path


def load_solution(path: str | os.PathLike, system: System | None = None) -> DPSolution:
    """Read a solution written by :func:`save_solution`; pass ``system`` for q_values/policy."""
    import h5py

    with h5py.File(path, "r") as f:
        settings = json.loads(f.attrs["settings"])
        V = f["V"][...]
        greedy = f["greedy"][...]
        axes = []
        i = 0
        while f"axis_{i}" in f:
            axes.append(f[f"axis_{i}"][...])
            i += 1
    if system is not None and json.loads(json.dumps(system.describe())) != settings["system"]:
        raise ValueError(f"{path}: the solution was computed for system {settings['system']}, "
                         f"not {system.describe()}")
    return DPSolution(axes=axes, V=V, greedy=greedy, settings=settings, system=system)


def solve_cached(system: System, n_steps: int, *, cache_dir: str | os.PathLike,
                 progress: Callable[[int, int], None] | None = None, **settings) -> DPSolution:
    """:func:`solve` with an HDF5 cache in ``cache_dir`` keyed by :func:`settings_key`.

    The key covers ``system.describe()`` (so a system must describe every parameter that
    changes its dynamics), ``n_steps``, the integrator, grid, scheme and its version.
    """
    st = _resolve(system, n_steps, settings.get("integrator", "euler"),
                  settings.get("resolution"), settings.get("box"),
                  settings.get("scheme", "auto"), settings.get("substeps", 10),
                  settings.get("zfactor", 8.0), settings.get("gh_order", 16))
    key = settings_key(st)
    path = Path(cache_dir) / f"dp-{system.name}-N{int(n_steps)}-{key}.h5"
    if path.exists():
        try:
            sol = load_solution(path, system)
            if settings_key(sol.settings) == key:
                return sol
        except (OSError, KeyError, ValueError):
            pass  # unreadable or stale: recompute and overwrite
    sol = solve(system, n_steps, progress=progress, **settings)
    save_solution(path, sol)
    return sol
