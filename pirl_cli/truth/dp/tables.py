"""The grid and the tables of the DP: axes, the smoothing grid (with the sub-cell refinement of
curved sets), the noise groups and the node table (used by :mod:`.solver` and :mod:`.solution`)."""

from __future__ import annotations

import math

import numpy as np
import torch

from pirl_cli.truth.dp.gaussian import (
    build_smoothing,
    z_grid,
)
from pirl_cli.truth.dp.grid import (
    FACE,
    OPEN,
    PERIODIC,
    TARGET,
    Axis,
    axis_nodes,
)
from pirl_cli.truth.dp.sets import curved_axes

SHARPEN_RATIO = 0.25  # Gauss--Hermite: the interpolation bias is corrected where h_i > s_i / 4
SUBCELL_RATIO = 0.25  # curved sets: the smoothed table is refined to spacing <= s_i / 4
MAX_REFINE = 8  # the largest sub-cell refinement factor per axis
_CHUNK = 2**17  # points per chunk in evaluations


def grid_ends(st: dict) -> list[tuple[str, str]]:
    """``(lo_end, hi_end)`` per axis from the settings."""
    out = []
    per = set(st.get("periodic", []))
    tf = st.get("target_face")
    for i, ((lo, hi), (slo, shi)) in enumerate(zip(st["box"], st["safe_box"], strict=True)):
        if i in per:
            out.append((PERIODIC, PERIODIC))
            continue
        le = FACE if slo is not None and lo == slo else OPEN
        he = FACE if shi is not None and hi == shi else OPEN
        if tf is not None and tf[0] == i:
            if tf[1] == "hi":
                he = TARGET
            else:
                le = TARGET
        out.append((le, he))
    return out


def grid_axes(st: dict) -> list[np.ndarray]:
    """The node coordinates per axis of the settings' grid."""
    per = set(st.get("periodic", []))
    return [axis_nodes(lo, hi, r, i in per)
            for i, ((lo, hi), r) in enumerate(zip(st["box"], st["resolution"], strict=True))]


def build_axes(st: dict, axes_np: list[np.ndarray]) -> list[Axis]:
    out = []
    for i, (nodes, (le, he)) in enumerate(zip(axes_np, grid_ends(st), strict=True)):
        lo, hi = st["box"][i]
        ax = Axis(torch.from_numpy(np.asarray(nodes, dtype=np.float64)),
                  float(nodes[0]) if le != PERIODIC else -math.pi,
                  float(nodes[-1]) if le != PERIODIC else math.pi, le, he)
        if st["scheme"] == "exact":
            s = float(st["noise_std"][i])
            ax.s = s
            ax.smoothed = s > 0
            if s > 0:
                z0, hz, nz = st["z_grid"][i]
                ax.z0, ax.hz, ax.nz = float(z0), float(hz), int(nz)
                if le == PERIODIC:  # one ghost point before the period, two after
                    ax.zper, ax.z0, ax.nz = int(nz), float(z0) - float(hz), int(nz) + 3
                build_smoothing(ax)
        out.append(ax)
    return out


def subcell_refinement(system, st: dict, spacing: list[float]) -> list[int]:
    """Per axis, the factor ``r_i`` by which the table the exact scheme smooths is finer than
    the grid where ``C`` or ``T`` has curved parts: ``r_i = ceil(h_i / (s_i / 4))`` on the axes
    the curved parts depend on (:func:`~.sets.curved_axes`), 1 on the others (and where
    ``h_i <= s_i / 4`` already), at most :data:`MAX_REFINE`.

    The DP then smooths ``a' + c' P g`` on the fine grid (:func:`smoothing_grid`): ``P g`` the
    multilinear interpolant of the node values at the fine nodes, ``a', c'`` the dual-cell
    fractions of the *fine* cells. Away from the curved boundary ``I_fine[P g] = I[g]`` (the
    grids nest), so nothing changes there; at the boundary the jump of ``1[C] I[g]`` is
    represented on cells ``r`` times smaller, its error ``O((h / r)^2)`` instead of ``O(h^2)``.
    The z grid (and the evaluation of ``S`` at the means) is the same; the smoothing's work
    grows by at most ``prod r_i`` on its first contraction."""
    axes = build_axes({**st, "scheme": "none"}, grid_axes(st))
    dep = curved_axes(system, axes)
    out = []
    for h, s, dpd in zip(spacing, st["noise_std"], dep, strict=True):
        r = math.ceil(h / (SUBCELL_RATIO * s) - 1e-9) if dpd and s > 0 else 1
        out.append(int(min(max(r, 1), MAX_REFINE)))
    return out


def smoothing_grid(st: dict, axes_np: list[np.ndarray]
                   ) -> tuple[list[np.ndarray], list[torch.Tensor | None] | None]:
    """The nodes of the table the exact scheme smooths and the prolongation from the grid to
    it: ``(axes_np, None)`` without sub-cell refinement; else the refined nodes (``r (n - 1) +
    1`` per axis, ``r K`` on a periodic axis, nesting the grid) and per axis the dense linear
    interpolation matrix ``P_i [n_fine, n]`` (``None`` where ``r_i = 1``)."""
    ref = (st.get("curved") or {}).get("refine")
    if not ref:
        return axes_np, None
    per = set(st.get("periodic", []))
    fine, prol = [], []
    for i, (nodes, r) in enumerate(zip(axes_np, ref, strict=True)):
        n = len(nodes)
        if r == 1:
            fine.append(nodes)
            prol.append(None)
            continue
        m = r * n if i in per else r * (n - 1) + 1
        t = torch.arange(m, dtype=torch.float64) / r
        b = torch.floor(t)
        if i in per:
            fine.append(axis_nodes(-math.pi, math.pi, m, True))
            b1 = torch.remainder(b + 1, n)
        else:
            fine.append(np.linspace(float(nodes[0]), float(nodes[-1]), m))
            b = b.clamp(max=n - 2)
            b1 = b + 1
        u = t - b
        P = torch.zeros(m, n, dtype=torch.float64)
        rows = torch.arange(m)
        P[rows, b.long()] += 1.0 - u
        P[rows, b1.long()] += u
        prol.append(P)
    return fine, prol


def prolong(g: torch.Tensor, prol: list[torch.Tensor | None] | None) -> torch.Tensor:
    """``g`` interpolated (multilinearly) onto the fine nodes of :func:`smoothing_grid`."""
    if prol is None:
        return g
    t = g
    for i, P in enumerate(prol):
        if P is None:
            continue
        before, after = math.prod(t.shape[:i]), math.prod(t.shape[i + 1:])
        t = torch.matmul(P, t.reshape(before, t.shape[i], after)).reshape(
            *t.shape[:i], P.shape[0], *t.shape[i + 1:])
    return t


def _action_noise(astd: list[list[float]], gbox, zfactor: float, pflags) -> dict:
    """``settings["action_noise"]``: the distinct per-axis noise std of the actions (``std``),
    each action's index into them (``groups``) and a z grid per level at the base ``zfactor``
    (not lowered again: the base z grid, of the smallest std, is the largest)."""
    levels: list[list[float]] = []
    groups = []
    for a in astd:
        if a not in levels:
            levels.append(a)
        groups.append(levels.index(a))
    zgs = [z_grid(gbox, lv, zfactor, pflags, 2**62)[0] for lv in levels]
    return {"std": levels, "groups": groups, "z_grids": zgs}


def action_groups(st: dict, axes_np: list[np.ndarray], axes: list[Axis] | None = None
                  ) -> list[tuple[slice | torch.Tensor, list[Axis]]]:
    """The smoothings of the exact scheme as ``[(actions, axes), ...]``: one for all actions
    (``slice(None)``, ``axes``) when ``sigma`` is constant, else one per distinct noise level of
    ``settings["action_noise"]`` (the indices of its actions and axes with its std and z grid:
    ``E[V(m(x, a) + s_a xi)] = (V * N(0, s_a^2))(m(x, a))``, exact for each level)."""
    an = st.get("action_noise")
    if an is None:
        return [(slice(None), axes if axes is not None else build_axes(st, axes_np))]
    groups = torch.as_tensor(an["groups"], dtype=torch.long)
    return [((groups == g).nonzero().reshape(-1),
             build_axes({**st, "noise_std": lv, "z_grid": zg}, axes_np))
            for g, (lv, zg) in enumerate(zip(an["std"], an["z_grids"], strict=True))]


def sharpen(g: torch.Tensor, axes: list[Axis]) -> torch.Tensor:
    """``g - sum_i D_i g / 12``, ``D_i`` the second difference along axis ``i``: at a face or
    target end node the second difference of its inner neighbour (copied); at an open end
    ``g_1 - g_0``, the second difference with a ghost node equal to the end node (the
    interpolant is extended *constantly* beyond an open end, not reflected); periodic on a
    periodic axis.

    The Gaussian smoothing of the multilinear interpolant ``I[g]`` of smooth node values is,
    to leading order, that of ``g + sum_i h_i^2 / 12 d_i^2 g`` (the hat basis adds the variance
    ``h_i^2 / 6`` along each axis: in Fourier ``sinc^2(w h / 2) = 1 - w^2 h^2 / 12 + ...``), a
    bias of ``O(h^2)`` per step that this correction of the node values removes. Applied on
    every grid of the exact scheme, else where the grid is coarse against the noise
    (:func:`~.solver.corrects_interpolation_bias`, :data:`SHARPEN_RATIO`); never along an axis
    the step does not smooth (the exact scheme's noiseless axes, evaluated at the point).
    """
    out = g.clone()
    for i, ax in enumerate(axes):
        if ax.n < 3 or not ax.smoothed:  # no smoothing along it: no bias to correct
            continue
        if ax.periodic:
            d2 = g.roll(1, i) - 2 * g + g.roll(-1, i)
        else:
            d2 = torch.zeros_like(g)
            mid = g.narrow(i, 0, ax.n - 2) - 2 * g.narrow(i, 1, ax.n - 2) + g.narrow(i, 2, ax.n - 2)
            d2.narrow(i, 1, ax.n - 2).copy_(mid)
            first, last = mid.narrow(i, 0, 1), mid.narrow(i, ax.n - 3, 1)
            if ax.lo_end == OPEN:
                first = g.narrow(i, 1, 1) - g.narrow(i, 0, 1)
            if ax.hi_end == OPEN:
                last = g.narrow(i, ax.n - 2, 1) - g.narrow(i, ax.n - 1, 1)
            d2.narrow(i, 0, 1).copy_(first)
            d2.narrow(i, ax.n - 1, 1).copy_(last)
        out -= d2 / 12.0
    return out


def node_table(g: torch.Tensor, frac, axes: list[Axis] | None = None,
               sharp: bool = False, prol=None) -> torch.Tensor:
    """The node values whose interpolant the DP smooths: ``g`` on a box, ``a + c g`` with the
    dual-cell fractions of curved sets (:mod:`pirl_cli.truth.dp.sets`); with ``sharp`` ``g``
    corrected for the interpolation bias first (:func:`sharpen`); with ``prol`` (sub-cell
    refinement, :func:`smoothing_grid`) ``g`` prolonged to the fine nodes, whose fractions
    ``frac`` then are."""
    if sharp:
        g = sharpen(g, axes)
    g = prolong(g, prol)
    if frac is None or frac is False:
        return g
    a, c = frac
    return a + c * g
