"""The safe set ``C`` and the target ``T`` as the DP sees them.

``C = B cap R``: ``B`` an axis-aligned (possibly unbounded) box, the *bounding box* of ``C``,
whose faces become grid ends with nodes on them (:func:`safe_box`), and ``R`` the rest (an
obstacle disc, say), a *curved* part. ``T`` is either a half-space ``{x_i >= c}`` (or ``<= c``)
whose face becomes a grid end too (:func:`target_face`: exact, like a face of ``C``), or curved.

Curved parts are represented on the grid by *dual-cell volume fractions* (:func:`fractions`):
node ``k`` carries ``c_k``, the fraction of its dual cell ``prod_i [x_k,i - h_i/2, x_k,i + h_i/2]``
(cut to the grid box) that lies in ``C \\ T``, and ``a_k``, the fraction in ``T``; the DP then
smooths the interpolant of ``w_k = a_k + c_k g_k`` (``g`` the continuation value) exactly, in
place of ``1[T] + 1[C \\ T] g``. The dual cells tile the box and the multilinear interpolant
integrates like the trapezoid rule, so ``h^d sum_k c_k = vol(C \\ T)`` exactly: the volume of
the sets is kept, and the representation error, first order in ``h`` for the plain indicator at
the nodes (a step moved by up to half a cell), becomes second order (the mismatch is a
zero-mean redistribution within one cell of the boundary). Fractions are estimated by
``m^d`` midpoint sub-samples of the band cells (those whose node and dual-cell corners disagree),
``m = 8`` (6 in 3-D). Pointwise values (``DPSolution.value``) apply the exact indicators of the
system at the point, and on a box-shaped ``C`` with half-space or no ``T`` every ``c_k = 1``,
``a_k = 0`` (nothing changes: beard).
"""

from __future__ import annotations

import math

import torch

from pirl_cli.truth.dp.grid import FACE, OPEN, PERIODIC, TARGET, TWO_PI, Axis, wrap

_CHUNK = 2**18
SUBSAMPLES = {1: 8, 2: 8, 3: 6}  # m: sub-samples per axis of a band cell
_NUDGE = 1e-6  # grid points on a face are tested this many cells inside


def _region(system, pad: float = 1.0) -> tuple[torch.Tensor, torch.Tensor]:
    """The hull of omega_D, omega_P (and omega_T's boxes), widened by ``pad`` times its width
    (at least 1) on each side."""
    boxes = [system.omega_D, system.omega_P]
    lo = torch.minimum(boxes[0].lo, boxes[1].lo)
    hi = torch.maximum(boxes[0].hi, boxes[1].hi)
    if getattr(system, "omega_T", None) is not None:
        lo = torch.minimum(lo, system.omega_T._lo.min(0).values.to(lo))
        hi = torch.maximum(hi, system.omega_T._hi.max(0).values.to(hi))
    w = torch.clamp(hi - lo, min=1.0)
    return lo - pad * w, hi + pad * w


def _chunked(fn, x: torch.Tensor) -> torch.Tensor:
    return torch.cat([fn(x[c:c + _CHUNK]) for c in range(0, x.shape[0], _CHUNK)]) \
        if x.shape[0] else fn(x)


def _exits(system, starts: torch.Tensor, i: int, sgn: float, scale: float) -> torch.Tensor:
    """Where walks from the (safe) ``starts`` along ``sgn e_i`` first leave ``C``: coordinate
    ``i`` of the exit (doubling steps from ``scale / 64``, then bisection); ``+-inf`` for a walk
    that never leaves, ``nan`` for an unsafe start."""
    d = starts.shape[1]
    e = torch.zeros(d, dtype=torch.float64)
    e[i] = sgn
    ks = scale * 2.0 ** (torch.arange(45, dtype=torch.float64) - 6)
    probe = starts[:, None, :] + ks[None, :, None] * e
    ok = system.is_safe(probe.reshape(-1, d)).reshape(starts.shape[0], -1)
    never = ok.all(1)
    first = (~ok).to(torch.int8).argmax(1)
    t_bad = ks[first]
    t_safe = torch.where(first > 0, ks[(first - 1).clamp(min=0)], 0.0)
    for _ in range(80):
        mid = 0.5 * (t_safe + t_bad)
        safe = system.is_safe(starts + mid[:, None] * e)
        t_safe = torch.where(safe, mid, t_safe)
        t_bad = torch.where(safe, t_bad, mid)
    out = starts[:, i] + sgn * t_bad
    out = torch.where(never, sgn * math.inf, out)
    return torch.where(system.is_safe(starts), out, math.nan)


def _furthest_exit(system, start: torch.Tensor, face: float, i: int, sgn: float,
                   scale: float) -> float:
    """Pattern search over the other coordinates for the furthest exit along ``sgn e_i`` (the
    extent of a curved ``C``, where walks from sample points stop short of it)."""
    d = start.shape[0]
    p = start.clone()
    delta = 0.0625 * scale
    while delta > 1e-11 * scale:
        cand = []
        for j in range(d):
            if j == i:
                continue
            for sj in (-1.0, 1.0):
                q = p.clone()
                q[j] += sj * delta
                cand.append(q)
        cand = torch.stack(cand)
        ex = _exits(system, cand, i, sgn, scale)
        ex = torch.where(torch.isnan(ex), -sgn * math.inf, ex)
        k = int((sgn * ex).argmax())
        if sgn * float(ex[k]) > sgn * face:
            face, p = float(ex[k]), cand[k]
        else:
            delta *= 0.5
    return face


def safe_box(system) -> list[list[float]]:
    """The bounding box ``B`` of the safe set as ``[[lo, hi], ...]`` (``+-inf`` unbounded).

    Uses ``system.safe_box`` if the system defines one; else, from the safe points among 8192
    uniform ones on the region of omega_D, omega_P (widened), takes per axis and direction the
    16 safe points furthest out and walks from each along the axis (doubling, then bisection)
    to where it leaves ``C``: the face is the furthest exit, ``inf`` when a walk never leaves
    (beyond ``2^38`` widths). Raises ``ValueError`` if no safe state is found or if a safe
    state lies outside the box found.
    """
    given = getattr(system, "safe_box", None)
    d = system.state_dim
    if given is not None:
        b = [[-math.inf if lo is None else float(lo), math.inf if hi is None else float(hi)]
             for lo, hi in given]
        if len(b) != d or any(not lo < hi for lo, hi in b):
            raise ValueError(f"system.safe_box must be {d} pairs [lo, hi] with lo < hi")
        return b
    rlo, rhi = _region(system)
    gen = torch.Generator().manual_seed(12345)
    centres = torch.stack([0.5 * (dom.lo + dom.hi) for dom in (system.omega_D, system.omega_P)])
    pts = torch.cat([centres, rlo + torch.rand(8192, d, generator=gen, dtype=torch.float64)
                     * (rhi - rlo)])
    sp = pts[system.is_safe(pts)]
    if sp.shape[0] == 0:
        raise ValueError(f"dp: no safe state of system {system.name!r} found around omega_D "
                         f"and omega_P; set system.safe_box")
    bounds = []
    for i in range(d):
        scale = max(1.0, float(system.omega_P.hi[i] - system.omega_P.lo[i]))
        side = []
        for sgn in (-1.0, 1.0):
            key = sgn * sp[:, i]
            starts = sp[key.topk(min(16, sp.shape[0])).indices]  # [S, d]
            exits = _exits(system, starts, i, sgn, scale)
            if bool(torch.isinf(exits).any()):  # some walk never leaves C: unbounded
                side.append(sgn * math.inf)
                continue
            best = int((sgn * exits).argmax())
            face = float(exits[best])
            if float((sgn * exits).max() - (sgn * exits).min()) > 1e-9 * scale and d > 1:
                face = _furthest_exit(system, starts[best], face, i, sgn, scale)
            side.append(float(f"{face:.12g}"))  # 0.9999999999999999 -> 1.0
        bounds.append(side)
    # verify: no safe state outside the box
    lo = torch.tensor([b[0] for b in bounds], dtype=torch.float64)
    hi = torch.tensor([b[1] for b in bounds], dtype=torch.float64)
    wlo, whi = _region(system, pad=2.0)
    x = wlo + torch.rand(8192, d, generator=gen, dtype=torch.float64) * (whi - wlo)
    outside = ((x < lo - 1e-9) | (x > hi + 1e-9)).any(-1)
    if bool((system.is_safe(x) & outside).any()):
        raise ValueError(f"dp: safe states of {system.name!r} found outside the bounding box "
                         f"{bounds} of its safe set; set system.safe_box")
    return bounds


def target_face(system, sbox: list[list[float]]) -> list | None:
    """``[axis, "lo" | "hi", c]`` if the target is the half-space ``{x_axis <= c}`` or
    ``{x_axis >= c}`` (within ``C``), else ``None`` (no target, or a curved one).

    Found from 8192 uniform states on the region of omega_D, omega_P, omega_T (widened, cut to
    ``C``'s faces): ``c`` separates the target states from the others along one axis; refined
    by bisection and checked on every sample.
    """
    if not system.reach:
        return None
    d = system.state_dim
    rlo, rhi = _region(system)
    for i, (slo, shi) in enumerate(sbox):
        if math.isfinite(slo):
            rlo[i] = max(float(rlo[i]), slo)
        if math.isfinite(shi):
            rhi[i] = min(float(rhi[i]), shi)
    gen = torch.Generator().manual_seed(54321)
    x = rlo + torch.rand(8192, d, generator=gen, dtype=torch.float64) * (rhi - rlo)
    x = x[system.is_safe(x)]
    inT = system.in_target(x)
    if not bool(inT.any()) or bool(inT.all()):
        return None
    for i in range(d):
        for side in ("hi", "lo"):
            xi_t, xi_n = x[inT, i], x[~inT, i]
            if side == "hi":
                sep = float(xi_n.max()) < float(xi_t.min())
                a, b = float(xi_n.max()), float(xi_t.min())
            else:
                sep = float(xi_n.min()) > float(xi_t.max())
                a, b = float(xi_n.min()), float(xi_t.max())
            if not sep:
                continue
            p = x[inT][0].clone()  # bisection along axis i through a target state
            for _ in range(200):
                mid = 0.5 * (a + b)
                if mid in (a, b):
                    break
                p[i] = mid
                if bool(system.in_target(p[None])[0]):
                    b = mid
                else:
                    a = mid
            c = float(f"{b:.12g}")
            pred = x[:, i] >= c if side == "hi" else x[:, i] <= c
            near = (x[:, i] - c).abs() < 1e-9
            if bool(((pred != inT) & ~near).any()):
                continue
            return [i, side, c]
    return None


# --------------------------------------------------------------------------------------------
# dual-cell fractions
# --------------------------------------------------------------------------------------------
def _indicators(system, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``(1[x in C \\ T], 1[x in T])`` (periodic coordinates wrapped)."""
    x = system.wrap(x)
    safe = _chunked(system.is_safe, x)
    tgt = _chunked(system.in_target, x) & safe if system.reach else torch.zeros_like(safe)
    return safe & ~tgt, tgt


def _mesh(coords: list[torch.Tensor]) -> torch.Tensor:
    return torch.stack(torch.meshgrid(*coords, indexing="ij"), -1).reshape(-1, len(coords))


def _node_coords(ax: Axis) -> torch.Tensor:
    if ax.periodic:
        return ax.nodes
    e = _NUDGE * ax.h
    return ax.nodes.clamp(ax.lo + e, ax.hi - e)


def _corner_coords(ax: Axis) -> torch.Tensor:
    h = ax.h
    if ax.periodic:
        return wrap(ax.nodes - 0.5 * h)
    c = torch.cat([ax.nodes - 0.5 * h, ax.nodes[-1:] + 0.5 * h])
    e = _NUDGE * h
    return c.clamp(ax.lo + e, ax.hi - e)


def fractions(system, axes: list[Axis], subsamples: int | None = None, detect_only: bool = False
              ) -> tuple[torch.Tensor, torch.Tensor] | bool | None:
    """Dual-cell fractions ``(a, c)`` (grid-shaped float64: in ``T``, in ``C \\ T``), or ``None``
    when every dual cell is wholly in ``C \\ T`` (no curved part seen on this grid: the exact
    face treatment suffices). ``detect_only``: just whether there is a curved part (bool).

    The target's half-space part, if it is a grid end, lies beyond the grid and is not seen.
    """
    d = len(axes)
    shape = tuple(ax.n for ax in axes)
    cn, tn = _indicators(system, _mesh([_node_coords(ax) for ax in axes]))
    cn, tn = cn.reshape(shape), tn.reshape(shape)
    cc, tc = _indicators(system, _mesh([_corner_coords(ax) for ax in axes]))
    cshape = tuple(ax.n if ax.periodic else ax.n + 1 for ax in axes)
    cc, tc = cc.reshape(cshape), tc.reshape(cshape)
    band = torch.zeros(shape, dtype=torch.bool)
    for combo in range(2**d):
        ci, ti = cc, tc
        for i, ax in enumerate(axes):
            o = (combo >> i) & 1
            idx = torch.arange(ax.n) + o
            if ax.periodic:
                idx = torch.remainder(idx, ax.n)
            ci, ti = ci.index_select(i, idx), ti.index_select(i, idx)
        band |= (ci != cn) | (ti != tn)
    curved = bool(band.any()) or not bool(cn.all())
    if detect_only:
        return curved
    if not curved:
        return None
    c = cn.to(torch.float64)
    a = tn.to(torch.float64)
    where = band.nonzero()  # [B, d]
    if where.shape[0]:
        m = int(subsamples or SUBSAMPLES.get(d, 6))
        u = (torch.arange(m, dtype=torch.float64) + 0.5) / m  # midpoints in [0, 1]
        offs = _mesh([u] * d)  # [m^d, d]
        per = max(1, _CHUNK // offs.shape[0])
        fc, fa = [], []
        for b0 in range(0, where.shape[0], per):
            wb = where[b0:b0 + per]
            lo = torch.empty(wb.shape[0], d, dtype=torch.float64)
            hi = torch.empty_like(lo)
            for i, ax in enumerate(axes):
                x = ax.nodes[wb[:, i]]
                lo[:, i] = x - 0.5 * ax.h
                hi[:, i] = x + 0.5 * ax.h
                if not ax.periodic:
                    lo[:, i] = lo[:, i].clamp(min=ax.lo)
                    hi[:, i] = hi[:, i].clamp(max=ax.hi)
            pts = lo[:, None, :] + offs[None] * (hi - lo)[:, None, :]
            ic, it = _indicators(system, pts.reshape(-1, d))
            fc.append(ic.reshape(wb.shape[0], -1).to(torch.float64).mean(-1))
            fa.append(it.reshape(wb.shape[0], -1).to(torch.float64).mean(-1))
        ix = tuple(where[:, i] for i in range(d))
        c[ix] = torch.cat(fc)
        a[ix] = torch.cat(fa)
    return a, c


def curved_axes(system, axes: list[Axis]) -> list[bool]:
    """Per axis: whether the indicators of ``C \\ T`` and ``T`` at the grid nodes vary along it
    (the axes a curved part depends on: dubins' obstacle disc varies along ``x`` and ``y``,
    not along the heading ``psi``)."""
    shape = tuple(ax.n for ax in axes)
    cn, tn = _indicators(system, _mesh([_node_coords(ax) for ax in axes]))
    cn, tn = cn.reshape(shape), tn.reshape(shape)
    out = []
    for i in range(len(axes)):
        first_c, first_t = cn.narrow(i, 0, 1), tn.narrow(i, 0, 1)
        out.append(bool((cn != first_c).any() or (tn != first_t).any()))
    return out


__all__ = ["FACE", "OPEN", "PERIODIC", "TARGET", "TWO_PI", "curved_axes", "fractions",
           "safe_box", "target_face"]
