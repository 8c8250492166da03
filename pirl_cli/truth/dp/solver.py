"""Settings and the backward recursion (see :mod:`pirl_cli.truth.dp` for the scheme)."""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence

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


def resolve(system, n_steps: int, integrator: str = "euler", resolution=None, box=None,
            scheme: str = "auto", substeps: int = 10, zfactor: float = 8.0,
            gh_order: int = 16, max_z: int | None = None) -> dict:
    """Validate the arguments and return the full settings dict (plain data)."""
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
    # periodic axes: the whole circle unless C has faces there (then an ordinary axis)
    periodic = []
    for i in getattr(system, "periodic", ()) or ():
        lo, hi = sbox[i]
        if math.isinf(lo) and math.isinf(hi):
            periodic.append(int(i))
        elif not (-math.pi < lo < hi < math.pi):
            raise ValueError(f"dp: coordinate {i} is periodic but the safe set's faces "
                             f"{[lo, hi]} there are not inside (-pi, pi)")
    tf = target_face(system, sbox)
    if tf is not None and tf[0] in periodic:
        tf = None  # a half-space in an angle is no half-space: treated as curved
    # grid box
    base = default_box(system, sbox)
    for i in periodic:
        base[i] = [-math.pi, math.pi]
    if box is None:
        gbox = [list(b) for b in base]
    else:
        b = [[float(lo), float(hi)] for lo, hi in box]
        if len(b) != d:
            raise ValueError(f"box must have {d} [lo, hi] pairs, got {box!r}")
        gbox = []
        for i, ((lo, hi), (slo, shi)) in enumerate(zip(b, sbox, strict=True)):
            if i in periodic:
                gbox.append([-math.pi, math.pi])
                continue
            if not lo < hi:
                raise ValueError(f"box side {i} is empty: {[lo, hi]}; need lo < hi")
            if (math.isfinite(slo) and lo > slo) or (math.isfinite(shi) and hi < shi):
                raise ValueError(
                    f"box side {i} {[lo, hi]} must cover the safe set's faces {[slo, shi]}"
                )
            gbox.append([max(lo, slo), min(hi, shi)])
    if tf is not None:
        i, side, c = tf
        lo, hi = gbox[i]
        if (side == "hi" and not (lo < c <= hi)) or (side == "lo" and not (lo <= c < hi)):
            raise ValueError(f"box side {i} {[lo, hi]} must reach the target face {c} "
                             f"(the grid ends there)")
        gbox[i] = [lo, c] if side == "hi" else [c, hi]
    # noise structure (probe on a coarse grid of the box)
    probe = torch.stack(torch.meshgrid(
        *[torch.linspace(lo, hi, 7, dtype=torch.float64) for lo, hi in gbox], indexing="ij"
    ), -1).reshape(-1, d)
    std = noise_std(system, probe)
    astd = None  # per action: a noise level that depends on the action only (control_noise)
    if std is None and scheme in ("auto", "exact"):
        astd = action_noise_std(system, probe)
        if astd is not None:  # the smallest level per axis sets the default grid and z grid
            std = [min((a[i] for a in astd if a[i] > 0), default=0.0) for i in range(d)]
    if scheme == "auto":
        scheme = "exact" if std is not None else "gauss-hermite"
    elif scheme == "exact" and std is None:
        raise ValueError("scheme 'exact' needs a diagonal sigma that is constant in the state "
                         "(it may depend on the action); use 'gauss-hermite'")
    smax, smin = noise_scale(system, probe)
    truncation = None
    if tf is not None and box is None:  # cut the unbounded side opposite the target face
        i, side, c = tf
        far = 0 if side == "hi" else 1
        if sbox[i][far] in (-math.inf, math.inf):
            sig = smax[i] / math.sqrt(system.dt)
            truncation = reach_truncation(system, n_steps, i, side, c, sig, probe)
            cut = c - truncation["distance"] if side == "hi" else c + truncation["distance"]
            cut = float(f"{cut:.6g}")
            gbox[i][far] = min(gbox[i][far], cut) if side == "hi" else max(gbox[i][far], cut)
            truncation["at"] = gbox[i][far]
    faces = [math.isfinite(a) or math.isfinite(b) or (tf is not None and tf[0] == i)
             for i, (a, b) in enumerate(sbox)]
    pflags = [i in periodic for i in range(d)]
    if resolution is None:
        if scheme == "exact":
            res = default_resolution(gbox, faces, std, periodic=pflags)
        else:  # noise scale per axis: the smallest row norm of sqrt(dt) sigma seen
            res = default_resolution(gbox, faces, smin, divisor=4.0, periodic=pflags)
    else:
        res = [resolution] * d if np.ndim(resolution) == 0 else list(resolution)
        if len(res) != d or any(int(r) != r or r < 2 for r in res):
            raise ValueError(f"resolution must be an int >= 2 or {d} of them, got {resolution!r}")
        res = [int(r) for r in res]
    zg = None
    if scheme == "exact":
        zg, zfactor = z_grid(gbox, std, float(zfactor), pflags,
                             MAX_Z if max_z is None else int(max_z))
    st = {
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
        "z_grid": zg,
        "gh_order": int(gh_order) if scheme == "gauss-hermite" else None,
    }
    # only where they apply, so that the settings (and cache keys) of a plain box-shaped safety
    # problem stay what they were
    if system.reach:
        st["problem"] = system.problem
    if periodic:
        st["periodic"] = periodic
    if astd is not None and scheme == "exact":
        st["action_noise"] = _action_noise(astd, gbox, float(zfactor), pflags)
    if tf is not None:
        st["target_face"] = tf
    if truncation is not None:
        st["truncation"] = truncation
    spacing = [(hi - lo) / (r if i in periodic else r - 1)
               for i, ((lo, hi), r) in enumerate(zip(gbox, res, strict=True))]
    scale = std if std is not None else smin
    if any(sc > 0 and h > SHARPEN_RATIO * sc for h, sc in zip(spacing, scale, strict=True)):
        st["sharpen"] = True
    curved = bool(fractions(system, build_axes({**st, "scheme": "none"}, grid_axes(st)),
                            detect_only=True))
    if curved:
        st["curved"] = {"method": "dual-cell fractions", "subsamples": SUBSAMPLES.get(d, 6)}
        if scheme == "exact":
            ref = subcell_refinement(system, st, spacing)
            if any(r > 1 for r in ref):
                st["curved"]["refine"] = ref
    if curved or system.reach or periodic:
        st["sets_version"] = SETS_VERSION
    return st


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
    st = resolve(system, n_steps, integrator, resolution, box, scheme, substeps, zfactor,
                 gh_order, max_z)
    axes_np = grid_axes(st)
    axes = build_axes(st, axes_np)
    sm_np, prol = smoothing_grid(st, axes_np)  # sub-cell refinement of curved sets, if any
    sm_axes = axes if prol is None else build_axes(st, sm_np)
    groups = action_groups(st, sm_np, sm_axes) if st["scheme"] == "exact" else None
    frac = fractions(system, sm_axes, st["curved"]["subsamples"]) if "curved" in st else None
    d = len(axes)
    grid_shape = tuple(ax.n for ax in axes)
    nodes = torch.stack(torch.meshgrid(*[ax.nodes for ax in axes], indexing="ij"), -1)
    nodes = nodes.reshape(-1, d)
    A = system.num_actions
    N = st["n_steps"]
    means = torch.cat([
        step_means(system, nodes[c0:c0 + _CHUNK], integrator, st["substeps"])
        for c0 in range(0, nodes.shape[0], _CHUNK)
    ])  # [Q, A, d]
    V = np.empty((N + 1, *grid_shape), dtype=np.float64)
    greedy = np.empty((N, *grid_shape), dtype=np.int16 if A < 2**15 else np.int64)
    # V_0: 1[C] (safety: the continuation value 1) or 1[T] (reach: 0 outside T)
    g = (torch.zeros if system.reach else torch.ones)(grid_shape, dtype=torch.float64)
    V[0] = g.numpy()
    # Gauss--Hermite: A * gh_order^w evaluation points per node
    per_chunk = max(2**20 // (A * (st["gh_order"] or 1) ** system.noise_dim), 1)
    sharp = st.get("sharpen", False)
    for n in range(1, N + 1):
        table = augment(node_table(g, frac, axes, sharp, prol), sm_axes,
                        ghost=st["scheme"] != "exact")
        q = torch.empty(nodes.shape[0], A, dtype=torch.float64)
        if st["scheme"] == "exact":  # one exact smoothing per noise level (one if constant)
            for idx, gax in groups:
                S = smooth_table(table, gax)
                na = A if isinstance(idx, slice) else int(idx.numel())
                per = max(_CHUNK // na, 1)
                for c0 in range(0, nodes.shape[0], per):
                    q[c0:c0 + per, idx] = eval_smoothed(S, gax, means[c0:c0 + per][:, idx])
                del S
        else:
            for c0 in range(0, nodes.shape[0], per_chunk):
                q[c0:c0 + per_chunk] = gh_expect(system, table, axes, nodes[c0:c0 + per_chunk],
                                                 means[c0:c0 + per_chunk], st["gh_order"])
        best, arg = q.max(-1)
        g = best.clamp(0.0, 1.0).reshape(grid_shape)
        V[n] = g.numpy()
        greedy[n - 1] = arg.reshape(grid_shape).numpy()
        if progress is not None:
            progress(n, N)
    st["solve_seconds"] = time.perf_counter() - t0
    return DPSolution(axes=axes_np, V=V, greedy=greedy, settings=st, system=system, _ax=axes,
                      _frac=frac if frac is not None else False, _grp=groups or [],
                      _sm=(sm_axes, prol) if prol is not None else None)
