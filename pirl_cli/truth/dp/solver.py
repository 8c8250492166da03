"""Settings and the backward recursion (see :mod:`pirl_cli.truth.dp` for the scheme)."""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import replace

import numpy as np
import torch

from pirl_cli.truth.dp.chain import (
    INTEGRATORS,
    action_noise_std,
    noise_scale,
    noise_std,
    step_means,
)
from pirl_cli.truth.dp.gaussian import (
    MAX_Z,
    eval_smoothed,
    gh_expect,
    smooth_table,
    z_grid,
)
from pirl_cli.truth.dp.grid import (
    augment,
    default_box,
    default_resolution,
)
from pirl_cli.truth.dp.sets import SUBSAMPLES, fractions, safe_box, target_face
from pirl_cli.truth.dp.settings import DPSettings, finite_or_none
from pirl_cli.truth.dp.solution import DPSolution
from pirl_cli.truth.dp.tables import (
    _CHUNK,
    SHARPEN_RATIO,
    _action_noise,
    action_groups,
    build_axes,
    grid_axes,
    node_table,
    smoothing_grid,
    subcell_refinement,
)

SCHEME_VERSION = 1
SETS_VERSION = 1  # of the representation of curved sets and targets (part of their cache key)
SCHEMES = ("auto", "exact", "gauss-hermite")
SHARPEN_EXACT = True  # the exact scheme corrects the interpolation bias on every grid (issue 19)
TRUNCATION_TOL = 1e-10  # a truncated side of a reach grid: reach probability below this


def reach_truncation(system, n_steps: int, axis: int, side: str, c: float, sigma: float,
                     probe: torch.Tensor, tol: float = TRUNCATION_TOL) -> dict:
    """Where to cut the unbounded side of a reach grid opposite the target face ``x_axis = c``.

    From a state at distance ``d`` from the face, the chain reaches ``T`` within ``N`` steps
    with probability at most that of the continuous path ``x + mu s + sigma W_s`` crossing the
    face by ``t = N dt``, ``mu`` the largest drift towards the target over the actions (and the
    grid's probe states): each Euler step's mean moves at most ``mu dt`` towards it and the
    chain's states are the path sampled at ``k dt``. That is the first-passage probability
    ``Phi((mu t - d) / (sigma sqrt t)) + exp(2 mu d / sigma^2) Phi(-(d + mu t) / (sigma sqrt t))``
    (:func:`pirl_cli.systems.analytic.first_passage_probability`), ``~ exp(-(d - mu t)^2 / (2
    sigma^2 t))`` for large ``d``; the side is cut at the smallest ``d`` where it is below ``tol``
    (reach1d, ``tau = 2``: ``d = 11.11``, ``x >= -9.11``). Beyond the cut the value (below
    ``tol``) is extended constantly. ``mu`` is exact for drifts bounded by the action (reach1d);
    for a state-dependent drift it is the largest seen on the probe states.
    """
    from pirl_cli.systems.analytic import first_passage_probability

    A = system.num_actions
    f = system.drift(probe.repeat_interleave(A, 0), system.actions.repeat(probe.shape[0], 1))
    toward = f[:, axis] if side == "hi" else -f[:, axis]
    mu = max(float(toward.max()), 0.0)
    t = n_steps * system.dt
    if t <= 0 or sigma <= 0:
        return {"axis": axis, "side": "lo" if side == "hi" else "hi", "distance": 0.0,
                "tol": tol, "drift_bound": mu, "sigma": sigma}
    lo, hi = 0.0, 1.0
    while first_passage_probability(t, -hi, 0.0, mu, sigma) > tol:
        hi *= 2.0
    for _ in range(100):
        mid = 0.5 * (lo + hi)
        if first_passage_probability(t, -mid, 0.0, mu, sigma) > tol:
            lo = mid
        else:
            hi = mid
    return {"axis": axis, "side": "lo" if side == "hi" else "hi", "distance": hi, "tol": tol,
            "drift_bound": mu, "sigma": sigma}


def check_arguments(n_steps, integrator: str, scheme: str, substeps, zfactor, gh_order) -> None:
    """A ``ValueError`` (one line) for an argument of :func:`solve` out of its range."""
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


def periodic_axes(system, safe: list[list[float]]) -> list[int]:
    """The system's periodic axes that are whole circles: a periodic axis on which ``C`` has
    faces is an ordinary axis (its faces must lie inside ``(-pi, pi)``)."""
    periodic = []
    for i in getattr(system, "periodic", ()) or ():
        lo, hi = safe[i]
        if math.isinf(lo) and math.isinf(hi):
            periodic.append(int(i))
        elif not (-math.pi < lo < hi < math.pi):
            raise ValueError(f"dp: coordinate {i} is periodic but the safe set's faces "
                             f"{[lo, hi]} there are not inside (-pi, pi)")
    return periodic


def half_space_target(system, safe: list[list[float]], periodic: list[int]) -> list | None:
    """``[axis, side, c]`` of a half-space target (a grid end, :func:`~.sets.target_face`);
    ``None`` if there is none or it lies in a periodic axis (no half-space in an angle: the
    target is then treated as curved)."""
    face = target_face(system, safe)
    return None if face is None or face[0] in periodic else face


def grid_box(system, safe: list[list[float]], periodic: list[int], target: list | None,
             box) -> list[list[float]]:
    """The grid box: ``box`` (default :func:`~.grid.default_box`) cut to the faces of ``C``
    (a side inside ``C`` is an error), ``[-pi, pi]`` on periodic axes, and ending at the face
    of a half-space target."""
    d = system.state_dim
    if box is None:
        out = default_box(system, safe)
        for i in periodic:
            out[i] = [-math.pi, math.pi]
        out = [list(side) for side in out]
    else:
        given = [[float(lo), float(hi)] for lo, hi in box]
        if len(given) != d:
            raise ValueError(f"box must have {d} [lo, hi] pairs, got {box!r}")
        out = []
        for i, ((lo, hi), (safe_lo, safe_hi)) in enumerate(zip(given, safe, strict=True)):
            if i in periodic:
                out.append([-math.pi, math.pi])
                continue
            if not lo < hi:
                raise ValueError(f"box side {i} is empty: {[lo, hi]}; need lo < hi")
            if (math.isfinite(safe_lo) and lo > safe_lo) or \
                    (math.isfinite(safe_hi) and hi < safe_hi):
                raise ValueError(f"box side {i} {[lo, hi]} must cover the safe set's faces "
                                 f"{[safe_lo, safe_hi]}")
            out.append([max(lo, safe_lo), min(hi, safe_hi)])
    if target is not None:
        i, side, c = target
        lo, hi = out[i]
        if (side == "hi" and not (lo < c <= hi)) or (side == "lo" and not (lo <= c < hi)):
            raise ValueError(f"box side {i} {[lo, hi]} must reach the target face {c} "
                             f"(the grid ends there)")
        out[i] = [lo, c] if side == "hi" else [c, hi]
    return out


def probe_states(box: list[list[float]], per_axis: int = 7) -> torch.Tensor:
    """``per_axis^d`` states on a coarse tensor grid of the box, where the noise structure and
    the drift bounds are read."""
    axes = [torch.linspace(lo, hi, per_axis, dtype=torch.float64) for lo, hi in box]
    return torch.stack(torch.meshgrid(*axes, indexing="ij"), -1).reshape(-1, len(box))


def noise_levels(system, probe: torch.Tensor, scheme: str
                 ) -> tuple[list[float] | None, list[list[float]] | None, str]:
    """``(noise_std, action_std, scheme)``: the per-axis step std where ``sqrt(dt) sigma`` is
    constant and diagonal-like (:func:`~.chain.noise_std`); else, for the exact scheme, the
    per-action levels where it depends on the action only (:func:`~.chain.action_noise_std`;
    ``noise_std`` is then the smallest positive level per axis, which sets the default grid and
    z grid); and the scheme, ``"auto"`` resolved (exact where the noise allows it)."""
    std = noise_std(system, probe)
    action_std = None
    if std is None and scheme in ("auto", "exact"):
        action_std = action_noise_std(system, probe)
        if action_std is not None:
            std = [min((a[i] for a in action_std if a[i] > 0), default=0.0)
                   for i in range(system.state_dim)]
    if scheme == "auto":
        scheme = "exact" if std is not None else "gauss-hermite"
    elif scheme == "exact" and std is None:
        raise ValueError("scheme 'exact' needs a diagonal sigma that is constant in the state "
                         "(it may depend on the action); use 'gauss-hermite'")
    return std, action_std, scheme


def cut_reach_grid(system, n_steps: int, safe: list[list[float]], target: list | None,
                   box: list[list[float]], probe: torch.Tensor, largest_std: list[float]
                   ) -> dict | None:
    """Reach-avoid with a half-space target and no box given: cut the unbounded side opposite
    the target face where the reach probability is below the tolerance
    (:func:`reach_truncation`, ``sigma`` from the largest step std). Changes ``box`` in place;
    returns the truncation's record (``None`` where nothing is cut)."""
    if target is None:
        return None
    i, side, c = target
    far = 0 if side == "hi" else 1
    if safe[i][far] not in (-math.inf, math.inf):
        return None
    sigma = largest_std[i] / math.sqrt(system.dt)
    truncation = reach_truncation(system, n_steps, i, side, c, sigma, probe)
    cut = c - truncation["distance"] if side == "hi" else c + truncation["distance"]
    cut = float(f"{cut:.6g}")
    box[i][far] = min(box[i][far], cut) if side == "hi" else max(box[i][far], cut)
    truncation["at"] = box[i][far]
    return truncation


def grid_resolution(box: list[list[float]], faces: list[bool], periodic: list[bool],
                    scheme: str, std: list[float] | None, smallest_std: list[float],
                    resolution) -> list[int]:
    """Nodes per axis: ``resolution`` (one int for all axes or one per axis, each >= 2), else
    the default (:func:`~.grid.default_resolution`; by the noise std for the exact scheme, by
    the smallest step scale and ``s / 4`` for Gauss--Hermite)."""
    d = len(box)
    if resolution is None:
        if scheme == "exact":
            return default_resolution(box, faces, std, periodic=periodic)
        return default_resolution(box, faces, smallest_std, divisor=4.0, periodic=periodic)
    res = [resolution] * d if np.ndim(resolution) == 0 else list(resolution)
    if len(res) != d or any(int(r) != r or r < 2 for r in res):
        raise ValueError(f"resolution must be an int >= 2 or {d} of them, got {resolution!r}")
    return [int(r) for r in res]


def curved_representation(system, settings: dict, spacing: list[float]) -> dict | None:
    """``settings["curved"]``: dual-cell fractions (and, in the exact scheme, the sub-cell
    refinement :func:`~.tables.subcell_refinement`) where ``C`` or ``T`` has curved parts on
    the grid; ``None`` where it has none."""
    axes = build_axes({**settings, "scheme": "none"}, grid_axes(settings))
    if not fractions(system, axes, detect_only=True):
        return None
    curved = {"method": "dual-cell fractions", "subsamples": SUBSAMPLES.get(system.state_dim, 6)}
    if settings["scheme"] == "exact":
        refine = subcell_refinement(system, settings, spacing)
        if any(r > 1 for r in refine):
            curved["refine"] = refine
    return curved


def corrects_interpolation_bias(exact: bool, spacing: list[float], scale: list[float]) -> bool:
    """Whether the node values are corrected for the smoothing bias of their interpolant
    (:func:`~.tables.sharpen`, ``g - sum_i D_i g / 12``).

    In the exact scheme: on every grid (:data:`SHARPEN_EXACT`), along the axes with noise. The
    Gaussian smoothing of the multilinear interpolant is that of ``g + sum_i h_i^2 / 12
    d_i^2 g``, a bias of ``O(h^2)`` per step that is *low* where ``g`` is concave, i.e. next to
    every wall of ``C``, where the DP's own greedy policy is checked against it (issue 19, item
    5). Measured (docs/systems/GROUND_TRUTH.md): on beard's default grid (``h = s / 6.3``) the
    uncorrected DP was up to 2.6e-4 below the Richardson extrapolation of it and the half
    spacing grid, the corrected one within 2.2e-7; two steps in a square at ``h = s / 16``:
    6.1e-5 below a quadrature reference, corrected 3.2e-6. In the Gauss--Hermite scheme only
    where the grid is coarse against the noise, some ``h_i > SHARPEN_RATIO s_i``. Along an
    axis without noise nothing is smoothed, so nothing is corrected (:func:`~.tables.sharpen`).
    """
    if exact and SHARPEN_EXACT and any(s > 0 for s in scale):
        return True
    return any(s > 0 and h > SHARPEN_RATIO * s for h, s in zip(spacing, scale, strict=True))


def resolve_settings(system, n_steps: int, integrator: str = "euler", resolution=None,
                     box=None, scheme: str = "auto", substeps: int = 10,
                     zfactor: float = 8.0, gh_order: int = 16,
                     max_z: int | None = None) -> DPSettings:
    """Validate the arguments of :func:`solve` and return its settings (:class:`DPSettings`):
    the safe set's box and periodic axes, a half-space target, the grid box, the noise
    structure and scheme, a reach grid's truncation, the resolution, the z grid, the
    sharpening and the representation of curved sets."""
    d = system.state_dim
    if not 1 <= d <= 3:
        raise ValueError(f"dp.solve supports state dimension 1..3, the system has {d}")
    check_arguments(n_steps, integrator, scheme, substeps, zfactor, gh_order)
    safe = safe_box(system)
    periodic = periodic_axes(system, safe)
    target = half_space_target(system, safe, periodic)
    box_ = grid_box(system, safe, periodic, target, box)
    probe = probe_states(box_)
    std, action_std, scheme = noise_levels(system, probe, scheme)
    largest_std, smallest_std = noise_scale(system, probe)
    truncation = cut_reach_grid(system, n_steps, safe, target, box_, probe, largest_std) \
        if box is None else None
    faces = [math.isfinite(lo) or math.isfinite(hi) or (target is not None and target[0] == i)
             for i, (lo, hi) in enumerate(safe)]
    pflags = [i in periodic for i in range(d)]
    res = grid_resolution(box_, faces, pflags, scheme, std, smallest_std, resolution)
    exact = scheme == "exact"
    zgrid = None
    if exact:
        zgrid, zfactor = z_grid(box_, std, float(zfactor), pflags,
                                MAX_Z if max_z is None else int(max_z))
    settings = DPSettings(
        system=system.describe(), dt=system.dt, n_steps=int(n_steps), integrator=integrator,
        substeps=int(substeps), resolution=res, box=box_,
        safe_box=[[finite_or_none(v) for v in side] for side in safe],
        scheme=scheme, scheme_version=SCHEME_VERSION,
        noise_std=std if exact else None, zfactor=float(zfactor) if exact else None,
        z_grid=zgrid, gh_order=int(gh_order) if scheme == "gauss-hermite" else None,
        problem=system.problem if system.reach else None, periodic=periodic or None,
        action_noise=_action_noise(action_std, box_, float(zfactor), pflags)
        if action_std is not None and exact else None,
        target_face=target, truncation=truncation)
    spacing = settings.spacing
    scale = std if std is not None else smallest_std
    if corrects_interpolation_bias(exact, spacing, scale):
        # along every axis (True), or in the exact scheme only along those with noise
        along = [i for i, s in enumerate(scale) if s > 0] if exact else list(range(d))
        settings = replace(settings, sharpen=True if len(along) == d else along)
    curved = curved_representation(system, settings.as_dict(), spacing)
    if curved is not None or system.reach or periodic:
        settings = replace(settings, curved=curved, sets_version=SETS_VERSION)
    return settings


def resolve(system, n_steps: int, integrator: str = "euler", resolution=None, box=None,
            scheme: str = "auto", substeps: int = 10, zfactor: float = 8.0,
            gh_order: int = 16, max_z: int | None = None) -> dict:
    """:func:`resolve_settings` in its plain-data form (:meth:`DPSettings.as_dict`: what a
    solution carries, ``solution.h5`` stores and the cache key hashes)."""
    return resolve_settings(system, n_steps, integrator, resolution, box, scheme, substeps,
                            zfactor, gh_order, max_z).as_dict()


def solve(
    system,
    n_steps: int,
    *,
    integrator: str = "euler",
    resolution: int | Sequence[int] | None = None,
    box: Sequence[Sequence[float]] | None = None,
    scheme: str = "auto",
    substeps: int = 10,
    zfactor: float = 8.0,
    gh_order: int = 16,
    max_z: int | None = None,
    progress: Callable[[int, int], None] | None = None,
) -> DPSolution:
    """Backward DP for ``V_0 .. V_N`` (see :mod:`pirl_cli.truth.dp` for the scheme).

    Args:
        system: a system with state dimension <= 3 (safety or reach-avoid).
        n_steps: ``N``; ``V_N = Psi*(N dt, .)`` of the discrete-time chain.
        integrator: ``"euler"`` or ``"rk4"`` (the mean of one step).
        resolution: grid nodes per axis (an int for all axes, or one per axis). Default: spacing
            ``s / 12`` across faces of ``C`` and ``s / 6`` along unbounded axes, ``s`` the per-step
            noise std (``[601, 401]`` on ``beard``), within a node budget (2^20 in 3-D); see
            :func:`default_resolution`.
        box: the grid box ``[[lo, hi], ...]``; sides where ``C`` is bounded are cut to its faces
            (a box side inside ``C`` is an error), periodic axes are ``[-pi, pi)``. Default: see
            :func:`default_box` (and the truncation of a reach grid, :func:`reach_truncation`).
        scheme: ``"exact"``, ``"gauss-hermite"`` or ``"auto"`` (exact when sigma allows).
        substeps: RK4 substeps per ``dt`` (``rk4`` only).
        zfactor: z-grid points per noise std (exact scheme).
        gh_order: Gauss--Hermite points per noise dimension (gauss-hermite scheme).
        max_z: the largest z table (entries) before ``zfactor`` is lowered (default 2^24).
        progress: called as ``progress(n, N)`` after each backward step.
    """
    t0 = time.perf_counter()
    config = resolve_settings(system, n_steps, integrator, resolution, box, scheme, substeps,
                              zfactor, gh_order, max_z)
    settings = config.as_dict()  # the plain-data form the tables read (and a solution keeps)
    exact = config.scheme == "exact"
    grid_nodes = grid_axes(settings)
    axes = build_axes(settings, grid_nodes)
    # the table the exact scheme smooths: the grid's, or sub-cell refined for curved sets
    smooth_nodes, prolongation = smoothing_grid(settings, grid_nodes)
    smooth_axes = axes if prolongation is None else build_axes(settings, smooth_nodes)
    noise_groups = action_groups(settings, smooth_nodes, smooth_axes) if exact else None
    cell_fractions = fractions(system, smooth_axes, config.curved["subsamples"]) \
        if config.curved else None
    d = len(axes)
    grid_shape = tuple(ax.n for ax in axes)
    nodes = torch.stack(torch.meshgrid(*[ax.nodes for ax in axes], indexing="ij"), -1)
    nodes = nodes.reshape(-1, d)
    A = system.num_actions
    N = config.n_steps
    means = torch.cat([
        step_means(system, nodes[c0:c0 + _CHUNK], integrator, config.substeps)
        for c0 in range(0, nodes.shape[0], _CHUNK)
    ])  # [Q, A, d]: m(x, a) at every node and action
    V = np.empty((N + 1, *grid_shape), dtype=np.float64)
    greedy = np.empty((N, *grid_shape), dtype=np.int16 if A < 2**15 else np.int64)
    # V_0: 1[C] (safety: the continuation value 1) or 1[T] (reach: 0 outside T)
    g = (torch.zeros if system.reach else torch.ones)(grid_shape, dtype=torch.float64)
    V[0] = g.numpy()
    # Gauss--Hermite: A * gh_order^w evaluation points per node
    nodes_per_chunk = max(2**20 // (A * (config.gh_order or 1) ** system.noise_dim), 1)
    for n in range(1, N + 1):
        table = augment(node_table(g, cell_fractions, axes, bool(config.sharpen), prolongation),
                        smooth_axes, ghost=not exact)
        q = torch.empty(nodes.shape[0], A, dtype=torch.float64)  # q_n(x, a) = E[V_{n-1}(x')]
        if exact:  # one exact smoothing per noise level (one if constant)
            for actions, level_axes in noise_groups:
                smoothed = smooth_table(table, level_axes)
                na = A if isinstance(actions, slice) else int(actions.numel())
                per = max(_CHUNK // na, 1)
                for c0 in range(0, nodes.shape[0], per):
                    q[c0:c0 + per, actions] = eval_smoothed(smoothed, level_axes,
                                                            means[c0:c0 + per][:, actions])
                del smoothed
        else:
            for c0 in range(0, nodes.shape[0], nodes_per_chunk):
                c1 = c0 + nodes_per_chunk
                q[c0:c1] = gh_expect(system, table, axes, nodes[c0:c1], means[c0:c1],
                                     config.gh_order)
        best, arg = q.max(-1)
        g = best.clamp(0.0, 1.0).reshape(grid_shape)
        V[n] = g.numpy()
        greedy[n - 1] = arg.reshape(grid_shape).numpy()
        if progress is not None:
            progress(n, N)
    settings["solve_seconds"] = time.perf_counter() - t0
    return DPSolution(axes=grid_nodes, V=V, greedy=greedy, settings=settings, system=system,
                      _ax=axes, _frac=cell_fractions if cell_fractions is not None else False,
                      _grp=noise_groups or [],
                      _sm=(smooth_axes, prolongation) if prolongation is not None else None)
