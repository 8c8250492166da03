"""The DP grid: axes and their ends, the default box and resolution, and interpolation.

An axis is a uniform set of nodes. A non-periodic axis has two *ends*, each one of

* ``"face"``: the end node lies on a face of the safe set ``C`` (the value is 0 beyond it; the
  stored node value is the limit from inside ``C``, ``C`` being open);
* ``"target"``: the end node lies on the face of a half-space target ``T = {x_i >= c}`` (or
  ``<= c``): the value is 1 on and beyond it; the stored node value is the limit from outside
  ``T``. The value 1 beyond is carried by a *virtual node* appended to the table along that
  axis (value 1), so that interpolation and the exact Gaussian smoothing treat it like any node;
* ``"open"``: ``C`` goes on beyond the end (an unbounded side cut by the grid box): the
  interpolant is extended by the constant edge value.

A periodic axis (an angle, ``system.periodic``) has nodes ``-pi + k 2 pi / K``, ``k < K``, no
duplicated endpoint; its interpolant is periodic (the cell from the last node to ``pi`` is
interpolated towards node 0).

Evaluations are gathers from a table: per axis a *part* gives, for every point, the table
indices and weights along that axis (:func:`gather_eval` forms the tensor product).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

TWO_PI = 2.0 * math.pi
FACE, TARGET, OPEN, PERIODIC = "face", "target", "open", "periodic"
_CUT = (FACE, TARGET)  # ends beyond which the interpolant of the nodes is not used
# default node budgets per dimension (the default spacing is coarsened uniformly to fit); 3-D:
# 2^21 since issue 19 (at 2^20, [109, 109, 88], dubins_reach's walls failed the near-boundary
# check, docs/systems/GROUND_TRUTH.md; at 2^21, [137, 137, 108], dubins and dubins_reach pass)
NODE_BUDGET = {1: 2**22, 2: 2**22, 3: 2**21}


@dataclass
class Axis:
    """One grid axis (float64 nodes) with its ends and, for the exact scheme, its z grid."""

    nodes: torch.Tensor
    lo: float
    hi: float  # periodic: pi (not a node)
    lo_end: str = OPEN
    hi_end: str = OPEN
    s: float = 0.0  # per-step noise std along this axis (exact scheme)
    z0: float = 0.0  # z grid of the smoothed table (exact scheme, s > 0)
    hz: float = 1.0
    nz: int = 0  # entries of the z grid (periodic: one period and 3 ghosts, z0 = -pi - hz)
    zper: int = 0  # periodic axis: points per period of the z grid
    W: torch.Tensor | None = None  # [nz, n_aug] exact smoothing matrix
    smoothed: bool = True  # the step smooths along this axis (not so: exact scheme, s = 0)

    @property
    def n(self) -> int:
        return int(self.nodes.shape[0])

    @property
    def periodic(self) -> bool:
        return self.lo_end == PERIODIC

    @property
    def h(self) -> float:
        if self.periodic:
            return TWO_PI / self.n
        return (self.hi - self.lo) / max(self.n - 1, 1)

    @property
    def offset(self) -> int:
        """Index of node 0 in the augmented table (1 when a virtual target node precedes)."""
        return 1 if self.lo_end == TARGET else 0

    @property
    def n_aug(self) -> int:
        return self.n + (self.lo_end == TARGET) + (self.hi_end == TARGET)

    @property
    def augmented(self) -> bool:
        return TARGET in (self.lo_end, self.hi_end)

    def inside(self, y: torch.Tensor) -> torch.Tensor:
        """Where the interpolant of the nodes applies (strictly inside cut ends)."""
        ok = torch.ones_like(y, dtype=torch.bool)
        if self.lo_end in _CUT:
            ok &= y > self.lo
        if self.hi_end in _CUT:
            ok &= y < self.hi
        return ok


def wrap(y: torch.Tensor) -> torch.Tensor:
    """Into ``[-pi, pi)``."""
    return torch.remainder(y + math.pi, TWO_PI) - math.pi


def axis_nodes(lo: float, hi: float, n: int, periodic: bool) -> np.ndarray:
    if periodic:
        return -math.pi + TWO_PI * np.arange(n) / n
    return np.linspace(lo, hi, n)


def augment(table: torch.Tensor, axes: list[Axis], ghost: bool = False) -> torch.Tensor:
    """The node table with a slab of ones for every virtual target node, and with ``ghost``
    a copy of node 0 after the last node of every periodic axis (so that the periodic
    interpolant reads consecutive entries)."""
    t = table
    for i, ax in enumerate(axes):
        if ax.augmented:
            shape = list(t.shape)
            shape[i] = 1
            one = torch.ones(shape, dtype=t.dtype)
            parts = ([one] if ax.lo_end == TARGET else []) + [t] + \
                ([one] if ax.hi_end == TARGET else [])
            t = torch.cat(parts, dim=i)
        elif ghost and ax.periodic:
            t = torch.cat([t, t.narrow(i, 0, 1)], dim=i)
    return t


# --------------------------------------------------------------------------------------------
# per-axis parts: (b, w): the weights w [..., k] of the k consecutive table entries from b [...]
# --------------------------------------------------------------------------------------------
def _linear2(t: torch.Tensor, n: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Linear weights on integer nodes ``0..n-1`` at ``t`` (constant beyond the ends)."""
    t = t.clamp(0.0, float(n - 1))
    b = torch.floor(t).clamp(0.0, float(max(n - 2, 0)))
    u = t - b
    if n == 1:
        return b.to(torch.long), torch.ones_like(t)[..., None]
    return b.to(torch.long), torch.stack((1.0 - u, u), dim=-1)


def cubic_weights(u: torch.Tensor) -> torch.Tensor:
    """Cubic Lagrange weights of the nodes 0, 1, 2, 3 at ``u``."""
    return torch.stack((
        -(u - 1.0) * (u - 2.0) * (u - 3.0) / 6.0,
        u * (u - 2.0) * (u - 3.0) / 2.0,
        -u * (u - 1.0) * (u - 3.0) / 2.0,
        u * (u - 1.0) * (u - 2.0) / 6.0,
    ), dim=-1)


def lagrange4(t: torch.Tensor, n: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Cubic Lagrange weights on integer nodes ``0..n-1`` at ``t`` (clamped into ``[0, n-1]``)."""
    t = t.clamp(0.0, float(n - 1))
    b = (torch.floor(t) - 1.0).clamp(0.0, float(n - 4))
    return b.to(torch.long), cubic_weights(t - b)


def linear_part(ax: Axis, y: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Interpolant of the node table along ``ax`` at ``y`` with the ends applied: 0 beyond a
    face, the virtual node (value 1) beyond a target face, constant beyond an open end,
    periodic on a periodic axis. Indices refer to the table of :func:`augment` with
    ``ghost=True``."""
    if ax.periodic:
        t = (wrap(y) + math.pi) / ax.h
        b = torch.floor(t).clamp(0.0, float(ax.n - 1))
        u = (t - b).clamp(0.0, 1.0)
        return b.to(torch.long), torch.stack((1.0 - u, u), dim=-1)
    b, w = _linear2((y - ax.lo) / ax.h if ax.n > 1 else torch.zeros_like(y), ax.n)
    w = w * ax.inside(y)[..., None].to(w.dtype)
    if not ax.augmented:
        return b, w
    if w.shape[-1] == 1:  # a single node: no room for a pair, use the node and the virtual
        w = torch.cat([w, torch.zeros_like(w)], -1)
    b = b + ax.offset
    if ax.hi_end == TARGET:  # beyond: the pair (last node, virtual node) with weights (0, 1)
        beyond = y >= ax.hi
        b = torch.where(beyond, ax.n_aug - 2, b)
        w = torch.where(beyond[..., None], torch.tensor([0.0, 1.0], dtype=w.dtype), w)
    if ax.lo_end == TARGET:  # beyond: the pair (virtual node, node 0) with weights (1, 0)
        beyond = y <= ax.lo
        b = torch.where(beyond, 0, b)
        w = torch.where(beyond[..., None], torch.tensor([1.0, 0.0], dtype=w.dtype), w)
    return b, w


def linear_rows(ax: Axis, y: torch.Tensor) -> torch.Tensor:
    """:func:`linear_part` as dense rows ``[Q, n_aug]`` over the table without ghost nodes."""
    b, w = linear_part(ax, y)
    idx = b[..., None] + torch.arange(w.shape[-1])
    if ax.periodic:
        idx = torch.remainder(idx, ax.n)
    rows = torch.zeros(y.shape[0], ax.n_aug, dtype=torch.float64)
    rows.scatter_add_(1, idx, w.to(torch.float64))
    return rows


def gather_eval(table: torch.Tensor, parts) -> torch.Tensor:
    """``sum_k prod_i w_i[., k_i] table[b_1 + k_1, ..., b_d + k_d]`` over per-axis parts
    ``(b [...], w [..., k_i])`` (``k_i`` consecutive entries from ``b`` along axis ``i``).

    The entries along the last axis are read as runs of ``k_d`` (a strided view of the table)
    and contracted first, then the other axes' weights.
    """
    d = len(parts)
    strides = [1] * d
    for i in range(d - 2, -1, -1):
        strides[i] = strides[i + 1] * table.shape[i + 1]
    flat = table.contiguous().reshape(-1)
    shape = parts[0][1].shape[:-1]
    bl, wl = parts[-1]
    kl = wl.shape[-1]
    base = bl
    off = torch.zeros(1, dtype=torch.long)
    wt = None
    for i in range(d - 1):
        b, w = parts[i]
        base = base + b * strides[i]
        off = (off[:, None] + torch.arange(w.shape[-1]) * strides[i]).reshape(-1)
        wt = w if wt is None else (wt[..., :, None] * w[..., None, :]).reshape(*shape, -1)
    runs = flat.as_strided((flat.numel() - kl + 1, kl), (1, 1))
    vals = runs[base[..., None] + off]  # [..., K', kl]
    v = (vals * wl[..., None, :]).sum(-1)
    return v.sum(-1) if wt is None else (v * wt).sum(-1)


# --------------------------------------------------------------------------------------------
# default box and resolution
# --------------------------------------------------------------------------------------------
def hull_box(system, i: int) -> tuple[float, float]:
    """``[lo, hi]`` of the hull of omega_D and omega_P along axis ``i``, stretched by 2."""
    hl = min(float(system.omega_D.lo[i]), float(system.omega_P.lo[i]))
    hh = max(float(system.omega_D.hi[i]), float(system.omega_P.hi[i]))
    c, r = 0.5 * (hl + hh), max(hh - hl, 1e-6)
    return c - r, c + r


def default_box(system, sbox: list[list[float]]) -> list[list[float]]:
    """Grid box: the faces of ``C`` where bounded, else the hull of omega_D, omega_P x 2."""
    out = []
    for i, (lo, hi) in enumerate(sbox):
        clo, chi = hull_box(system, i)
        out.append([lo if math.isfinite(lo) else clo, hi if math.isfinite(hi) else chi])
    return out


def nice_floor(v: float) -> float:
    """The largest ``{1, 2, 2.5, 5} x 10^k`` not above ``v``."""
    e = math.floor(math.log10(v))
    for m in (5.0, 2.5, 2.0, 1.0):
        if m * 10.0**e <= v * (1 + 1e-12):
            return m * 10.0**e
    return 10.0 ** (e - 1) * 5.0


def _periodic_count(h: float) -> int:
    """Nodes on a periodic axis for spacing about ``h``: a multiple of 4 (so that 0, +-pi/2 and
    -pi are nodes)."""
    return max(4, 4 * math.ceil(TWO_PI / h / 4.0 - 1e-9))


def default_resolution(box: list[list[float]], faces: list[bool],
                       noise_std: list[float] | None, divisor: float = 12.0,
                       periodic: list[bool] | None = None, budget: int | None = None
                       ) -> list[int]:
    """Default node counts: spacing ``s_i / 12`` on axes with faces of ``C`` (or of ``T``), ``s_i
    / 6`` else.

    ``s_i`` is the per-step noise std along the axis (the smallest positive one if the axis is
    noiseless), the spacing rounded down to a 1-2-2.5-5 number. The value varies fastest
    across the faces of ``C`` (on the scale of ``s``), hence the finer spacing there. On
    ``beard`` (``s = 0.0632``): spacing 0.01 in ``x1 in [-3, 3]`` and 0.005 in ``x2 in [-1, 1]``,
    i.e. ``[601, 401]`` nodes; :func:`convergence_report` gives the error. The Gauss--Hermite
    scheme uses ``divisor = 4`` (``s / 4`` and ``s / 2``): its error near ``dC`` is set by the
    quadrature, and it costs ``gh_order^w`` evaluations per node. A periodic axis gets a
    multiple of 4 nodes over ``[-pi, pi)``. If the product exceeds ``budget`` (default
    :data:`NODE_BUDGET`: 2^21 nodes in 3-D) every spacing is multiplied by the same factor
    until it fits (dubins: ``[137, 137, 108]``).
    """
    d = len(box)
    periodic = periodic or [False] * d
    pos = [s for s in (noise_std or []) if s > 0]
    fallback = min(pos) if pos else min(hi - lo for lo, hi in box) / 20.0
    hs = []
    for i in range(d):
        s = noise_std[i] if noise_std and noise_std[i] > 0 else fallback
        hs.append(nice_floor(s / (divisor if faces[i] else divisor / 2)))

    def counts(scale: float) -> list[int]:
        out = []
        for (lo, hi), h, per in zip(box, hs, periodic, strict=True):
            if per:
                out.append(_periodic_count(h * scale))
            else:
                out.append(max(int(round((hi - lo) / (h * scale))) + 1, 3))
        return out

    res = counts(1.0)
    cap = NODE_BUDGET.get(d, 2**20) if budget is None else int(budget)
    if math.prod(res) > cap:
        scale = (math.prod(res) / cap) ** (1.0 / d)
        res = counts(scale)
        while math.prod(res) > cap:
            scale *= 1.02
            res = counts(scale)
    return res
