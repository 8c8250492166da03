"""The convergence report: how much ``V_N`` moves when the discretisation is refined."""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence

import numpy as np

from pirl_cli.truth.dp.gaussian import MAX_Z
from pirl_cli.truth.dp.grid import OPEN
from pirl_cli.truth.dp.solution import DPSolution

VARIANTS = ("half_spacing", "wide_box", "fine_quadrature", "fine_controls")
BOUNDARY_STEPS = 1  # near-boundary states: within this many steps' reach of dC or dT
BOUNDARY_COUNT = 16  # states per near-boundary set
BOUNDARY_SEED = 0


def report_sets(system) -> dict:
    """The system's evaluation sets by name (a 256-state sample of omega_P if it names none)."""
    names = list(system.evaluation.get("sets") or {})
    if names:
        return {name: system.eval_set(name) for name in names}
    from pirl_cli.systems.evalsets import sample_set

    return {"sample256": sample_set("sample256", 256, 0, system.omega_P.tolist())}


def step_reach(system, steps: int = BOUNDARY_STEPS, probe=None) -> list[float]:
    """Per axis, how far ``steps`` steps of the chain carry a state: ``3 sqrt(steps) s_i +
    steps dt max|f_i|`` (``s_i`` the largest per-step noise std along axis ``i``, ``f`` the
    drift over ``probe`` states and all actions; default probe: 4096 uniform states of
    omega_P)."""
    import torch

    from pirl_cli.truth.dp.chain import noise_scale

    if probe is None:
        g = torch.Generator().manual_seed(BOUNDARY_SEED + 1)
        lo, hi = system.omega_P.lo.double(), system.omega_P.hi.double()
        probe = lo + torch.rand(4096, system.state_dim, generator=g, dtype=torch.float64) \
            * (hi - lo)
    smax, _ = noise_scale(system, probe)
    A = system.num_actions
    f = system.drift(probe.repeat_interleave(A, 0), system.actions.double().repeat(
        probe.shape[0], 1)).double()
    fmax = f.abs().max(0).values.tolist()
    return [3.0 * math.sqrt(steps) * s + steps * system.dt * v
            for s, v in zip(smax, fmax, strict=True)]


def boundary_sets(system, count: int = BOUNDARY_COUNT, seed: int = BOUNDARY_SEED,
                  steps: int = BOUNDARY_STEPS, candidates: int = 2**16) -> dict:
    """Seeded samples of states of ``C \\ T`` near each kind of boundary, as evaluation sets
    (``kind="sample"``), at most ``count`` states each:

    * ``near_dC_faces``: within reach of a face of the bounding box of ``C`` (walls, angle
      limits: grid ends with nodes on them);
    * ``near_dC_curved``: within reach of a curved part of ``dC`` (an obstacle: dual-cell
      fractions);
    * ``near_dT``: within reach of the target (reach-avoid).

    "Within reach": some probe ``x +- r_i e_i`` (``r`` = :func:`step_reach`, ``steps`` steps
    of noise at 3 std and of the largest drift) leaves the box, lies in the curved unsafe part
    or in ``T``. The candidates are ``candidates`` uniform states of omega_P (``seed``), in
    order. A set no state falls into is absent (beard has no curved part, no target)."""
    import torch

    from pirl_cli.systems.evalsets import EvalSet
    from pirl_cli.truth.dp.sets import safe_box

    d = system.state_dim
    r = torch.tensor(step_reach(system, steps), dtype=torch.float64)
    g = torch.Generator().manual_seed(int(seed))
    lo, hi = system.omega_P.lo.double(), system.omega_P.hi.double()
    x = lo + torch.rand(candidates, d, generator=g, dtype=torch.float64) * (hi - lo)
    x = x[system.is_safe(system.wrap(x))]
    if system.reach:
        x = x[~system.in_target(system.wrap(x))]
    box = torch.tensor(safe_box(system), dtype=torch.float64)  # +-inf where unbounded
    face = torch.zeros(x.shape[0], dtype=torch.bool)
    curved = torch.zeros_like(face)
    target = torch.zeros_like(face)
    for i in range(d):
        for sgn in (-1.0, 1.0):
            p = x.clone()
            p[:, i] += sgn * r[i]
            out = (p[:, i] <= box[i, 0]) | (p[:, i] >= box[i, 1])  # never on a periodic axis
            pw = system.wrap(p)
            safe = system.is_safe(pw)
            face |= out
            curved |= ~out & ~safe
            if system.reach:
                target |= safe & system.in_target(pw)
    out = {}
    for name, mask in (("near_dC_faces", face), ("near_dC_curved", curved),
                       ("near_dT", target)):
        pts = x[mask][:count]
        if pts.shape[0]:
            out[name] = EvalSet(name, "sample", pts.contiguous())
    return out


def compare(a: DPSolution, b: DPSolution, sets: dict) -> dict:
    """Per set: max and mean ``|V_N^b - V_N^a|``, ``b``'s mean and the change of the mean."""
    out = {}
    for name, es in sets.items():
        va = a.value(a.n_steps, es.starts).numpy()
        vb = b.value(b.n_steps, es.starts).numpy()
        diff = np.abs(va - vb)
        out[name] = {"max_abs_change": float(diff.max()), "mean_abs_change": float(diff.mean()),
                     "mean": float(vb.mean()), "mean_change": float(vb.mean() - va.mean())}
    return out


def refined_resolution(st: dict) -> list[int]:
    """Half the spacing on every axis: ``2 n - 1`` nodes (``2 K`` on a periodic axis)."""
    per = set(st.get("periodic", []))
    return [2 * r if i in per else 2 * r - 1 for i, r in enumerate(st["resolution"])]


def wide_box(st: dict) -> tuple[list[list[float]], list[int]]:
    """Every open (unbounded, cut) side pushed out by a quarter of the box, same spacing."""
    from pirl_cli.truth.dp.tables import grid_ends

    box, res = [], []
    for (lo, hi), r, (le, he) in zip(st["box"], st["resolution"], grid_ends(st), strict=True):
        if le == "periodic":
            box.append([lo, hi])
            res.append(r)
            continue
        h = (hi - lo) / (r - 1)
        k = int(round(0.25 * (hi - lo) / h))
        nlo = lo - k * h if le == OPEN else lo
        nhi = hi + k * h if he == OPEN else hi
        box.append([nlo, nhi])
        res.append(r + (k if le == OPEN else 0) + (k if he == OPEN else 0))
    return box, res


def convergence_report(
    system,
    n_steps: int,
    *,
    integrator: str = "euler",
    resolution: int | Sequence[int] | None = None,
    box: Sequence[Sequence[float]] | None = None,
    scheme: str = "auto",
    progress: Callable[[str], None] | None = None,
    base: DPSolution | None = None,
    variants: Sequence[str] = VARIANTS,
    sets: dict | None = None,
    **kwargs,
) -> dict:
    """Solve at the chosen settings (or take ``base``) and at refined ones; report the change
    of ``V_N`` on the system's evaluation sets.

    Variants: ``"half_spacing"`` (``2 n - 1`` nodes per axis, ``2 K`` on a periodic one),
    ``"wide_box"`` (each open side of the box pushed out by a quarter of its width, same
    spacing; absent when there is none), ``"fine_quadrature"`` (``zfactor`` doubled, the z
    table's cap raised to let it, or ``gh_order`` doubled), ``"fine_controls"`` (only for a
    system whose actions are a control grid of ``L`` levels per input,
    :func:`~.controls.with_control_grid`: ``2 L - 1`` levels, which nest the first grid, same
    state grid and quadrature). For each, per evaluation set: max and mean absolute change of
    ``V_N``, the mean and its change; ``max_abs_change`` over all sets.
    """
    from pirl_cli.truth.dp import solver

    if base is None:
        base = solver.solve(system, n_steps, integrator=integrator, resolution=resolution,
                            box=box, scheme=scheme, **kwargs)
    st = base.settings
    sets = report_sets(system) if sets is None else sets
    report = {
        "settings": {k: v for k, v in st.items() if k != "system"},
        "sets": list(sets),
        "base": {"solve_seconds": st["solve_seconds"],
                 **{name: {"mean": base.mean_on(es)} for name, es in sets.items()}},
    }
    if progress:
        progress("base")
    plan = {}
    if "half_spacing" in variants:
        plan["half_spacing"] = dict(resolution=refined_resolution(st), box=st["box"])
    if "wide_box" in variants:
        wbox, wres = wide_box(st)
        if wbox != st["box"]:
            plan["wide_box"] = dict(resolution=wres, box=wbox)
    if "fine_quadrature" in variants:
        kw = {}
        if st["scheme"] == "exact":  # the z table may grow 8-fold (3-D: not capped again)
            kw["zfactor"] = 2 * st["zfactor"]
            kw["max_z"] = 8 * max(MAX_Z, math.prod(g[2] for g in st["z_grid"] if g))
        else:
            kw["gh_order"] = 2 * st["gh_order"]
        plan["fine_quadrature"] = dict(resolution=st["resolution"], box=st["box"], **kw)
    levels = getattr(system, "control_levels", None)
    if "fine_controls" in variants and levels is not None:
        kw = {"zfactor": st["zfactor"]} if st["scheme"] == "exact" else \
            {"gh_order": st["gh_order"]}
        plan["fine_controls"] = dict(resolution=st["resolution"], box=st["box"], **kw,
                                     _levels=2 * int(levels) - 1)
    for name, v in plan.items():
        v = dict(v)
        sys_v = system
        if "_levels" in v:
            from pirl_cli.truth.dp.controls import with_control_grid

            sys_v = with_control_grid(system, v.pop("_levels"))
        extra = {**kwargs, **v}
        sol = solver.solve(sys_v, n_steps, integrator=integrator, scheme=st["scheme"], **extra)
        changes = compare(base, sol, sets)
        report[name] = {
            "resolution": sol.settings["resolution"],
            "box": sol.settings["box"],
            "solve_seconds": sol.settings["solve_seconds"],
            "max_abs_change": max(c["max_abs_change"] for c in changes.values()),
            **changes,
        }
        if sys_v is not system:
            report[name]["control_levels"] = sys_v.control_levels
            report[name]["controls"] = sys_v.num_actions
        elif "zfactor" in v or "gh_order" in v:
            report[name]["zfactor"] = sol.settings["zfactor"]
            report[name]["gh_order"] = sol.settings["gh_order"]
        del sol
        if progress:
            progress(name)
    return report
