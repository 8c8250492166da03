"""``pirl solve``: the exact maximal safety (or reach-avoid) probability by dynamic
programming (docs/design.md §5, 9.1), its result files and convergence report.

For every system with at most 3 state coordinates and either problem: ``solution.h5`` (the DP
solution), the value on every evaluation set of the system (``mean_<set>`` and the set's values
in ``sets``), a figure of the policy set where it is a 1-D grid (a line) or a 2-D grid or slice
(a heatmap; else the first such set), the closed form where the system has one, and with
``convergence=true`` the convergence report (half spacing, wider box, finer quadrature, on the
evaluation sets) and a Monte Carlo cross-check of the DP-greedy policy at a few states of the
system (:func:`cross_check_points`). Larger systems are refused (:func:`validate_solve`).

``control_levels=L`` maximises over a grid of ``L`` values per control input over
``system.control_box`` (``L^m`` controls) instead of the system's action set, so ``Psi*`` is the
continuous-control optimum up to that grid. The system is wrapped, not rebuilt
(:func:`pirl_cli.truth.dp.with_control_grid`: the same object with its ``actions`` replaced and
``describe()`` recording ``control_grid``, which keys the cache and is saved in
``solution.h5``), so it works alike for every system, whether or not its constructor takes
``actions``/``action_levels``. The greedy policy of such a solution takes its controls from the
grid; the convergence report adds ``fine_controls`` (``2 L - 1`` levels, nesting the first grid).
"""

from __future__ import annotations

import logging
import time
from pathlib import Path

import numpy as np
import torch
from omegaconf import DictConfig, OmegaConf

from pirl_cli.config import ConfigError, whole_steps
from pirl_cli.jobs.montecarlo import cache_dir, set_threads
from pirl_cli.progress import Progress, callback
from pirl_cli.systems.build import build_system
from pirl_cli.truth import dp, montecarlo
from pirl_cli.truth.dp import storage as dp_storage
from pirl_cli.truth.dp.confirm import confirm_boundary_check

log = logging.getLogger("pirl")  # Hydra's job logging: stderr and solve.log

MAX_STATE_DIM = 3
DP_WORK_COPIES = 4  # the step means, Q, and the smoothing's temporaries (per node and action)
CROSS_CHECK_COUNT = 6  # states of the Monte Carlo cross-check
BOUNDARY_PATHS = 20000  # paths per state of the near-boundary check (SE <= 0.0035)
BOUNDARY_Z = 2.0  # the check passes where V_N >= MC - BOUNDARY_Z * SE at every state


def validate_solve(cfg: DictConfig, system=None):
    """Check a ``pirl solve`` config before anything runs; returns the system.

    One-line :class:`ConfigError` for a system with more than 3 state coordinates (no grid DP:
    Monte Carlo is its ground truth), a bad integrator, a horizon that is not a whole number
    of steps or a bad ``control_levels``; with ``control_levels`` set the returned system has the
    control grid as its actions (:func:`pirl_cli.truth.dp.with_control_grid`).
    """
    system = build_system(cfg.system) if system is None else system
    if system.state_dim > MAX_STATE_DIM:
        raise ConfigError(
            f"system {system.name!r} has {system.state_dim} state coordinates; the grid DP of "
            f"pirl solve handles at most {MAX_STATE_DIM}: use `pirl montecarlo "
            f"system={system.name}` (Monte Carlo of a policy) for its ground truth")
    if cfg.integrator not in dp.INTEGRATORS:
        raise ConfigError(f"integrator={cfg.integrator!r} is invalid: use one of "
                          f"{', '.join(dp.INTEGRATORS)}")
    if not float(cfg.tau) > 0:
        raise ConfigError(f"tau={cfg.tau!r} is invalid: the outlook horizon must be > 0")
    whole_steps(float(cfg.tau), system.dt, "tau")
    levels = cfg.get("control_levels")
    if levels is not None:
        try:
            system = dp.with_control_grid(system, levels)
        except ValueError as exc:
            raise ConfigError(str(exc)) from None
    return system


def cross_check_points(system, sol: dp.DPSolution, n_steps: int,
                       count: int = CROSS_CHECK_COUNT) -> torch.Tensor:
    """States of the Monte Carlo cross-check, taken from the system's own evaluation sets:
    ``count`` states of its first sample set (else of its critic set), spread evenly over those
    whose value is not trivial (``0.02 < V_N < 0.98``), topped up with the first others."""
    sets = dp.report_sets(system)
    pick = next((es for es in sets.values() if es.kind == "sample"), None)
    if pick is None:
        try:
            pick = sets.get(system.eval_names()[0]) or next(iter(sets.values()))
        except ValueError:
            pick = next(iter(sets.values()))
    x = pick.starts.to(torch.float64)
    v = sol.value(n_steps, x)
    live = ((v > 0.02) & (v < 0.98)).nonzero().reshape(-1).tolist()
    if len(live) > count:
        live = [live[int(round(k))] for k in np.linspace(0, len(live) - 1, count)]
    rest = [i for i in range(x.shape[0]) if i not in set(live)]
    return x[(live + rest)[:count]]


def cross_check(system, sol: dp.DPSolution, n_steps: int, paths: int, integrator: str,
                seed: int = 0) -> list[dict]:
    """MC of the DP-greedy policy at :func:`cross_check_points` against ``V_N`` there."""
    x = cross_check_points(system, sol, n_steps)
    v = sol.value(n_steps, x).double().numpy()
    p, se = montecarlo.safety_probability(
        system, sol.policy(), x, n_steps, paths, integrator=integrator,
        generator=torch.Generator().manual_seed(seed), dtype=torch.float64)
    return [{"x": pt.tolist(), "V": float(vv), "mc": float(pp), "se": float(ss),
             "z": float((pp - vv) / ss) if ss > 0 else 0.0}
            for pt, vv, pp, ss in zip(x, v, p, se, strict=True)]


def boundary_check(system, sol: dp.DPSolution, n_steps: int, paths: int, integrator: str,
                   seed: int = 0, sets: dict | None = None) -> dict:
    """The DP against Monte Carlo of its own greedy policy on the near-boundary states
    (:func:`pirl_cli.truth.dp.boundary_sets`): the optimum is no less than any policy's value, so a
    DP that resolves the boundaries has ``V_N(x) >= MC(x) - 2 SE`` at (almost) every state.

    Per state ``margin = V_N - MC + 2 SE`` (negative: the DP is below its own policy by more
    than 2 SE); the SE is ``sqrt((p (1 - p) + 1 / M) / M)`` (``M`` paths; not 0 where every
    path agrees). A correct DP still has each margin negative with probability ~2.3 % (one
    side of 2 SE), so over ``S`` states some are expected (``expected_below_by_chance``); a
    set ``passed`` when no state is below ``MC - z_S SE``, ``z_S`` the one-sided Bonferroni
    level of 5 % over its states (2.73 for 16), and the mean of ``V_N - MC`` is above
    ``-2 SE`` of that mean. Per set: states, values, estimates, margins, the worst margin and
    state, the count below 2 SE."""
    from scipy.stats import norm

    sets = dp.boundary_sets(system) if sets is None else sets
    out = {"paths": int(paths), "z": BOUNDARY_Z, "sets": {}}
    pol = sol.policy()
    for k, (name, es) in enumerate(sets.items()):
        x = es.starts.to(torch.float64)
        v = sol.value(n_steps, x).double().numpy()
        p, _ = montecarlo.safety_probability(
            system, pol, x, n_steps, paths, integrator=integrator,
            generator=torch.Generator().manual_seed(seed + 1000 * (k + 1)), dtype=torch.float64)
        p = np.asarray(p, dtype=np.float64)
        se = np.sqrt((p * (1.0 - p) + 1.0 / paths) / paths)
        margin = v - p + BOUNDARY_Z * se
        zs = float(norm.isf(0.05 / len(v)))
        diff = v - p
        pooled = float(diff.mean() + 2.0 * np.sqrt((se**2).sum()) / len(v))
        worst = int(np.argmin(margin))
        out["sets"][name] = {
            "states": x.tolist(), "V": v.tolist(), "mc": p.tolist(), "se": se.tolist(),
            "margin": margin.tolist(), "worst_margin": float(margin[worst]),
            "worst_state": x[worst].tolist(), "mean_mc_minus_V": float(-diff.mean()),
            "below_2se": int((margin < 0).sum()),
            "expected_below_by_chance": float(len(v) * norm.sf(BOUNDARY_Z)),
            "z_family": zs, "worst_family_margin": float((diff + zs * se).min()),
            "mean_margin": pooled,
            "passed": bool((diff + zs * se >= 0).all() and pooled >= 0)}
    out["worst_margin"] = min((s["worst_margin"] for s in out["sets"].values()), default=0.0)
    out["passed"] = all(s["passed"] for s in out["sets"].values())
    return out


def closed_form_check(system, sol: dp.DPSolution, n_steps: int, es) -> dict:
    """The closed form ``Psi*(tau, x)`` (continuous time) on an evaluation set against the DP of
    the chain: the difference is the discrete-monitoring bias, of order ``sqrt(dt)`` (DESIGN
    9.2), plus the DP's own error."""
    tau = n_steps * system.dt
    v = sol.value(n_steps, es.starts).double().numpy()
    cf = np.asarray(system.closed_form(tau, es.starts.double()).detach().cpu().numpy(),
                    dtype=np.float64).reshape(-1)
    d = v - cf
    return {"set": es.name, "mean_dp": float(v.mean()), "mean_closed_form": float(cf.mean()),
            "mean_diff": float(d.mean()), "max_abs_diff": float(np.abs(d).max()),
            "mean_abs_diff": float(np.abs(d).mean()), "closed_form": es.to_json(cf),
            "note": "closed form of the continuous-time problem; the chain's DP differs by the "
                    "discrete-monitoring bias, of order sqrt(dt)"}


def _plot_set(system):
    """The policy set if it is a 1-D or 2-D grid, else the first such set (or ``None``)."""
    sets = dp.report_sets(system)
    try:
        first = [sets[system.eval_names()[1]]]
    except (ValueError, KeyError):
        first = []
    for es in first + list(sets.values()):
        if es.kind == "grid" and len(es.axes) in (1, 2):
            return es
    return None


def _kwargs(cfg: DictConfig) -> dict:
    kwargs = {"integrator": str(cfg.integrator)}
    if cfg.resolution is not None:
        kwargs["resolution"] = OmegaConf.to_container(cfg.resolution) \
            if not isinstance(cfg.resolution, int) else int(cfg.resolution)
    if cfg.box is not None:
        kwargs["box"] = OmegaConf.to_container(cfg.box)
    return kwargs


def estimate(system, n_steps: int, kwargs: dict, cached: str | None = None) -> dict:
    """The memory of a DP solve, stated before it starts (issue 22 item 2); a ConfigError,
    one line, only if it cannot fit. ``V_0..V_N`` (float64) and the greedy tables (int16) of
    every node, plus the step means and the Q table of every node and action (float64,
    ``DP_WORK_COPIES`` copies for the smoothing's temporaries). ``cached``: the file of the
    solution where the cache holds it (then no time is needed)."""
    from pirl_cli.jobs.montecarlo import _available_bytes, mib
    from pirl_cli.truth.dp import solver

    try:
        st = solver.resolve(system, n_steps, kwargs.get("integrator", "euler"),
                            kwargs.get("resolution"), kwargs.get("box"))
    except ValueError as exc:
        raise ConfigError(str(exc)) from None
    res = [int(r) for r in st["resolution"]]
    nodes, A, d = int(np.prod(res)), system.num_actions, system.state_dim
    need = nodes * ((n_steps + 1) * 8 + n_steps * 2) + DP_WORK_COPIES * nodes * A * (d + 1) * 8
    avail = _available_bytes()
    if avail is not None and need > avail:
        raise ConfigError(f"the DP grid {' x '.join(map(str, res))} x {n_steps} steps needs "
                          f"about {mib(need)}, more than the {mib(avail)} available: lower "
                          f"resolution= or tau=")
    line = (f"pirl solve: {system.name}, grid {' x '.join(map(str, res))} ({nodes} nodes) x "
            f"{A} actions x {n_steps} steps, {st['scheme']} scheme; memory about {mib(need)}; "
            + (f"time: none, the solution is cached ({cached})" if cached is not None else
               "time: estimated from the first backward step, stated when it is done"))
    return {"bytes": int(need), "line": line, "resolution": res}


def timed(progress, n_steps: int, say):
    """``progress`` that also states, once the first backward step is done, the time the
    whole solve will take (N times that step: the steps cost the same, the setup before the
    first is already in it)."""
    t0 = time.perf_counter()

    def update(n: int, total: int) -> None:
        if n == 1:
            t1 = time.perf_counter() - t0
            say(f"pirl solve: the first of {n_steps} backward steps took {t1:.1f} s: about "
                f"{t1 * n_steps:.0f} s in all")
        progress(n, total)

    return update


def result_table(doc: dict) -> str:
    """The plain-text result of ``pirl solve`` (without ``--json``): the mean of Psi* on
    every evaluation set, the closed-form and convergence checks when present, and where the
    files are."""
    what = "reach-avoid" if doc.get("problem") == "reach_avoid" else "safety"
    lines = [f"pirl solve: exact maximal {what} probability of {doc['system']}, "
             f"tau={doc['tau']} ({doc['n_steps']} steps), {doc['integrator']}"]
    sets = doc.get("sets") or {}
    width = max([len("set"), *map(len, sets)])
    lines.append(f"  {'set':<{width}}  {'states':>7}  {'mean Psi*':>9}")
    for name, st in sets.items():
        count = int(np.asarray(st.get("values", [])).size) or "-"
        lines.append(f"  {name:<{width}}  {count!s:>7}  {st['mean']:>9.4f}")
    cf = doc.get("closed_form")
    if cf:
        lines.append(f"  closed form on {cf['set']}: mean {cf['mean_closed_form']:.4f} "
                     f"(DP - closed form: mean {cf['mean_diff']:+.4f}, max |.| "
                     f"{cf['max_abs_diff']:.4f})")
    bc = doc.get("boundary_check")
    if bc:
        replicated = [k for k, st in bc["sets"].items() if "confirmation" in st]
        lines.append(f"  near-boundary check: {'passed' if bc['passed'] else 'FAILED'} "
                     f"(worst margin {bc['worst_margin']:+.4f}"
                     + (f"; replicated on fresh paths: {', '.join(replicated)}" if replicated
                        else "") + ")")
    if "mc_cross_check" in doc:
        lines.append(f"  Monte Carlo cross-check: max |z| {doc['mc_cross_check']['max_abs_z']:.2f}")
    lines.append(f"  solution: {doc['file']}")
    lines += [f"  figure: {p}" for p in doc.get("figures") or []]
    lines.append(f"  wall time {doc['wall_s']:.1f} s (DP {doc['solve_s']:.1f} s)")
    return "\n".join(lines)


def run_solve(cfg: DictConfig, run_dir: str | Path) -> dict:
    """The ``pirl solve`` job."""
    t0 = time.perf_counter()
    set_threads(cfg)
    system = validate_solve(cfg)
    n_steps = whole_steps(float(cfg.tau), system.dt, "tau")
    kwargs = _kwargs(cfg)
    cached = None
    if cfg.cache:
        path, _ = dp_storage.cache_path(system, n_steps, cache_dir(cfg.cache_dir), **kwargs)
        cached = str(path) if path.exists() else None
    log.info(estimate(system, n_steps, kwargs, cached)["line"])
    with Progress("solve", n_steps, setting=cfg.get("progress"), unit="steps") as bar:
        step = timed(callback(bar), n_steps, log.info)
        if cfg.cache:
            sol = dp.solve_cached(system, n_steps, cache_dir=cache_dir(cfg.cache_dir),
                                  progress=step, **kwargs)
        else:
            sol = dp.solve(system, n_steps, progress=step, **kwargs)
    solve_s = time.perf_counter() - t0
    run_dir = Path(run_dir)
    dp.save_solution(run_dir / "solution.h5", sol)
    result = {"run_dir": str(run_dir), "file": str(run_dir / "solution.h5"),
              "system": system.name, "problem": system.problem, "tau": float(cfg.tau),
              "n_steps": n_steps, "integrator": str(cfg.integrator),
              "control_levels": getattr(system, "control_levels", None),
              "controls": dp.controls_of(system), "settings": sol.settings,
              "solve_s": solve_s}
    sets = dp.report_sets(system)
    result["sets"] = {}
    for name, es in sets.items():
        v = sol.value(n_steps, es.starts).double()
        result[f"mean_{name}"] = float(v.mean())
        result["sets"][name] = {"mean": float(v.mean()), **es.to_json(v)}
    if cfg.plot:
        es = _plot_set(system)
        if es is not None:
            from pirl_cli.plots import plot_on_set

            label = "reach-avoid probability" if system.reach else "safety probability"
            lv = getattr(system, "control_levels", None)
            ctl = f", {lv} control levels" if lv is not None else ""
            path = plot_on_set(run_dir / "solution.png", es, sol.value(n_steps, es.starts),
                               system=system, label=label,
                               title=f"exact Psi*(tau={cfg.tau}) on {es.name}, "
                                     f"{cfg.integrator}{ctl}")
            if path is not None:
                result["figures"] = [str(path)]
    if system.has_closed_form:
        ps = sets.get(system.eval_names()[1]) if system.evaluation.get("sets") else None
        result["closed_form"] = closed_form_check(system, sol, n_steps,
                                                  ps or next(iter(sets.values())))
    if cfg.convergence:
        near = dp.boundary_sets(system)
        result["convergence"] = dp.convergence_report(system, n_steps, base=sol,
                                                      sets={**sets, **near}, **kwargs)
        first = boundary_check(
            system, sol, n_steps, int(cfg.get("boundary_paths") or BOUNDARY_PATHS),
            str(cfg.integrator), int(cfg.seed), sets=near)
        # a set that fails is replicated on 5x fresh paths and judged on those alone
        # (docs/systems/GROUND_TRUTH.md: one stage raises false alarms on an exact DP)
        result["boundary_check"] = confirm_boundary_check(
            system, sol, n_steps, first, str(cfg.integrator), int(cfg.seed))
        checks = cross_check(system, sol, n_steps, int(cfg.mc_paths), str(cfg.integrator),
                             int(cfg.seed))
        result["mc_cross_check"] = {"paths": int(cfg.mc_paths), "points": checks,
                                    "max_abs_z": max(abs(c["z"]) for c in checks)}
    result["wall_s"] = time.perf_counter() - t0
    return result
