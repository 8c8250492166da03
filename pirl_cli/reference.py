"""Ground-truth jobs: ``pirl montecarlo`` and ``pirl solve`` (DESIGN 4-5), and the cached exact
solution that ``pirl evaluate`` compares against.

The numerics live in :mod:`pirl_cli.montecarlo` and :mod:`pirl_cli.dp` (which depend on systems
only); this module turns a config into those calls, writes the result files and returns the
JSON-able summary.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import torch
from omegaconf import DictConfig, OmegaConf

from . import dp, montecarlo
from .config import ConfigError, build_system, whole_steps
from .rng import derived_generator
from .storage import atomic_h5, stamp

MC_FORMAT = "pirl-montecarlo"
POLICIES = ("nominal", "checkpoint", "optimal", "constant", "random")
DEFAULT_CACHE = "outputs/.cache/dp"  # unless $PIRL_CACHE_DIR names another (cluster scratch)
CACHE_ENV = "PIRL_CACHE_DIR"


def cache_dir(given: str | Path | None = None) -> Path:
    """Where DP solutions are cached: ``given``, else ``$PIRL_CACHE_DIR``, else
    :data:`DEFAULT_CACHE` (relative to the working directory)."""
    import os

    return Path(given or os.environ.get(CACHE_ENV) or DEFAULT_CACHE)
# start states of the Monte Carlo cross-check of the DP: the interior, and close to dC
CROSS_CHECK_POINTS = ((0.0, 0.0), (0.6, 0.5), (-1.0, 0.9), (1.2, -0.95), (0.0, 0.98))


def _threads(cfg: DictConfig) -> None:
    if cfg.get("threads") is not None:
        if int(cfg.threads) < 1:
            raise ConfigError(f"threads={cfg.threads!r} is invalid: need a positive integer")
        torch.set_num_threads(int(cfg.threads))


def exact_solution(system, n_steps: int, integrator: str = "euler",
                   cache: str | Path | None = None, use_cache: bool = True,
                   progress=None) -> dp.DPSolution:
    """``Psi*`` of the discrete-time chain by DP, cached by its settings."""
    if integrator not in dp.INTEGRATORS:
        raise ConfigError(f"integrator={integrator!r} is invalid: use one of "
                          f"{', '.join(dp.INTEGRATORS)}")
    if use_cache:
        return dp.solve_cached(system, n_steps, cache_dir=cache_dir(cache), integrator=integrator,
                               progress=progress)
    return dp.solve(system, n_steps, integrator=integrator, progress=progress)


def grid_from_cfg(cfg: DictConfig):
    """``(x1, x2, starts)`` for ``grid=paper100|eval10|custom``."""
    if cfg.grid == "custom":
        if cfg.box is None or cfg.resolution is None:
            raise ConfigError("grid=custom needs box=[[x1_lo,x1_hi],[x2_lo,x2_hi]] and "
                              "resolution=N (or [n1,n2])")
        return montecarlo.make_grid(box=OmegaConf.to_container(cfg.box),
                                    resolution=OmegaConf.to_container(cfg.resolution)
                                    if not isinstance(cfg.resolution, int) else cfg.resolution)
    if cfg.grid not in montecarlo.GRIDS:
        raise ConfigError(f"grid={cfg.grid!r} is invalid: use one of "
                          f"{', '.join([*montecarlo.GRIDS, 'custom'])}")
    return montecarlo.make_grid(cfg.grid)


def _explicit_system(overrides: list[str]) -> bool:
    return any(o.split("=", 1)[0].lstrip("+~").split(".")[0].split("/")[0] == "system"
               for o in overrides if "=" in o)


def policies_from_cfg(cfg: DictConfig, overrides: list[str], generator: torch.Generator
                      ) -> tuple[object, list[tuple[str, object, torch.Generator]]]:
    """``(system, [(label, policy, generator), ...])`` for ``cfg.policy``: one entry per member
    of a checkpoint (``member=k`` one, ``member=ensemble`` the greedy policy of the members'
    mean Q), each with its own stream; the other policies share ``generator``."""
    if cfg.policy not in POLICIES:
        raise ConfigError(f"policy={cfg.policy!r} is invalid: use one of {', '.join(POLICIES)}")
    if cfg.policy == "checkpoint":
        from .critic import Critic

        if not cfg.checkpoint:
            raise ConfigError("policy=checkpoint needs checkpoint=PATH (a checkpoint.h5)")
        critic = Critic.load(cfg.checkpoint)
        requested = build_system(cfg.system)
        if _explicit_system(overrides) and requested.describe() != critic.system.describe():
            raise ConfigError(
                f"checkpoint={cfg.checkpoint} was trained on system {critic.system.name!r} "
                f"({critic.system.describe()}), not the requested {requested.describe()}; drop "
                f"the system override")
        member = cfg.get("member")
        grid = str(cfg.grid)
        if member == "ensemble":
            return critic.system, [(f"ensemble of {critic.K} (seeds {critic.seeds})",
                                    critic.policy("ensemble"),
                                    derived_generator("mc", int(cfg.seed), "ensemble",
                                                      *critic.seeds, grid))]
        if member is not None and (not isinstance(member, int) or not 0 <= member < critic.K):
            raise ConfigError(f"member={member!r} is invalid: use null (every member), 0.."
                              f"{critic.K - 1} or ensemble")
        ks = range(critic.K) if member is None else [member]
        # each member its own stream, the one `pirl evaluate` uses on the same named grid
        return critic.system, [(f"member{k} (seed {critic.seeds[k]})", critic.policy(k),
                                derived_generator("mc", int(cfg.seed), "member",
                                                  critic.seeds[k], grid)) for k in ks]
    system = build_system(cfg.system)
    if cfg.policy == "nominal":
        if not system.has_nominal:
            raise ConfigError(f"policy=nominal: system {system.name!r} has no nominal controller")
        return system, [("nominal", montecarlo.nominal_policy(system), generator)]
    if cfg.policy == "constant":
        u = OmegaConf.to_container(cfg.u) if not isinstance(cfg.u, int | float) else cfg.u
        return system, [(f"constant u={u}", montecarlo.constant_policy(system, u), generator)]
    if cfg.policy == "random":
        return system, [("random", montecarlo.random_policy(system, generator), generator)]
    n = whole_steps(float(cfg.tau), system.dt, "tau")
    sol = exact_solution(system, n, str(cfg.integrator))
    return system, [("optimal (DP greedy)", sol.policy(), generator)]


def run_montecarlo(cfg: DictConfig, run_dir: str | Path, overrides: list[str]) -> dict:
    """The ``pirl montecarlo`` job."""
    t0 = time.perf_counter()
    _threads(cfg)
    if not float(cfg.tau) > 0:
        raise ConfigError(f"tau={cfg.tau!r} is invalid: the outlook horizon must be > 0")
    if int(cfg.paths) < 1:
        raise ConfigError(f"paths={cfg.paths!r} is invalid: need at least 1 path per start")
    if cfg.integrator not in montecarlo.INTEGRATORS:
        raise ConfigError(f"integrator={cfg.integrator!r} is invalid: use one of "
                          f"{', '.join(montecarlo.INTEGRATORS)}")
    x1, x2, starts = grid_from_cfg(cfg)
    gen = torch.Generator().manual_seed(int(cfg.seed))
    system, policies = policies_from_cfg(cfg, overrides, gen)
    n_steps = whole_steps(float(cfg.tau), system.dt, "tau")
    members = []
    for lab, pol, g in policies:
        p, se = montecarlo.safety_probability(
            system, pol, starts, n_steps, int(cfg.paths), integrator=str(cfg.integrator),
            substeps=int(cfg.substeps), generator=g)
        members.append({"policy": lab, "grid": montecarlo.to_grid(p, x1, x2),
                        "se": montecarlo.to_grid(se, x1, x2), "mean": float(p.mean()),
                        "se_mean": montecarlo.grid_mean_se(se)})
    run_dir = Path(run_dir)
    settings = {"policy": str(cfg.policy), "checkpoint": cfg.checkpoint,
                "member": cfg.get("member"), "tau": float(cfg.tau),
                "n_steps": n_steps, "paths": int(cfg.paths), "seed": int(cfg.seed),
                "integrator": str(cfg.integrator), "substeps": int(cfg.substeps),
                "system": system.describe()}
    with atomic_h5(run_dir / "montecarlo.h5") as f:
        stamp(f, MC_FORMAT, OmegaConf.to_yaml(cfg))
        f.attrs["settings"] = OmegaConf.to_yaml(OmegaConf.create(settings))
        f.attrs["policies"] = "\n".join(m["policy"] for m in members)
        f.create_dataset("x1", data=x1, track_times=False)
        f.create_dataset("x2", data=x2, track_times=False)
        f.create_dataset("probability", data=np.stack([m["grid"] for m in members]),
                         track_times=False)
        f.create_dataset("standard_error", data=np.stack([m["se"] for m in members]),
                         track_times=False)
    figures = []
    if cfg.plot and system.state_dim == 2:
        from .plots import plot_safety_map

        for k, m in enumerate(members):
            path = run_dir / ("montecarlo.png" if k == 0 else f"montecarlo_member{k}.png")
            plot_safety_map(path, x1, x2, m["grid"], system=system,
                            title=f"{m['policy']}: Psi(tau={cfg.tau}), {cfg.integrator}, "
                                  f"{cfg.paths} paths")
            figures.append(str(path))
    first = members[0]
    result = {
        "run_dir": str(run_dir), "file": str(run_dir / "montecarlo.h5"), "figures": figures,
        **settings, "mean": first["mean"], "se_mean": first["se_mean"],
        "x1": x1.tolist(), "x2": x2.tolist(), "grid": first["grid"].tolist(),
        "wall_s": time.perf_counter() - t0,
    }
    if len(members) > 1:
        result["members"] = [{"policy": m["policy"], "mean": m["mean"], "se_mean": m["se_mean"],
                              "grid": m["grid"].tolist()} for m in members]
    return result


def cross_check(system, sol: dp.DPSolution, n_steps: int, paths: int, integrator: str,
                seed: int = 0) -> list[dict]:
    """MC of the DP-greedy policy at :data:`CROSS_CHECK_POINTS` against ``V_N`` there."""
    x = torch.tensor(CROSS_CHECK_POINTS, dtype=torch.float64)
    v = sol.value(n_steps, x).double().numpy()
    p, se = montecarlo.safety_probability(
        system, sol.policy(), x, n_steps, paths, integrator=integrator,
        generator=torch.Generator().manual_seed(seed), dtype=torch.float64)
    return [{"x": list(pt), "V": float(vv), "mc": float(pp), "se": float(ss),
             "z": float((pp - vv) / ss) if ss > 0 else 0.0}
            for pt, vv, pp, ss in zip(CROSS_CHECK_POINTS, v, p, se, strict=True)]


def run_solve(cfg: DictConfig, run_dir: str | Path) -> dict:
    """The ``pirl solve`` job."""
    t0 = time.perf_counter()
    _threads(cfg)
    system = build_system(cfg.system)
    if not float(cfg.tau) > 0:
        raise ConfigError(f"tau={cfg.tau!r} is invalid: the outlook horizon must be > 0")
    n_steps = whole_steps(float(cfg.tau), system.dt, "tau")
    if cfg.integrator not in dp.INTEGRATORS:
        raise ConfigError(f"integrator={cfg.integrator!r} is invalid: use one of "
                          f"{', '.join(dp.INTEGRATORS)}")
    kwargs = {"integrator": str(cfg.integrator)}
    if cfg.resolution is not None:
        kwargs["resolution"] = OmegaConf.to_container(cfg.resolution) \
            if not isinstance(cfg.resolution, int) else int(cfg.resolution)
    if cfg.box is not None:
        kwargs["box"] = OmegaConf.to_container(cfg.box)
    if cfg.cache:
        sol = dp.solve_cached(system, n_steps, cache_dir=cache_dir(cfg.cache_dir), **kwargs)
    else:
        sol = dp.solve(system, n_steps, **kwargs)
    solve_s = time.perf_counter() - t0
    run_dir = Path(run_dir)
    dp.save_solution(run_dir / "solution.h5", sol)
    result = {"run_dir": str(run_dir), "file": str(run_dir / "solution.h5"),
              "tau": float(cfg.tau), "n_steps": n_steps, "integrator": str(cfg.integrator),
              "settings": sol.settings, "solve_s": solve_s}
    if system.state_dim == 2:
        for name in montecarlo.GRIDS:
            result[f"mean_{name}"] = sol.grid_mean(name, n_steps)
        if cfg.plot:
            from .plots import plot_safety_map

            x1, x2 = montecarlo.GRIDS["paper100"]
            plot_safety_map(run_dir / "solution.png", x1, x2, sol.grid_values("paper100"),
                            system=system, title=f"exact Psi*(tau={cfg.tau}), {cfg.integrator}")
            result["figures"] = [str(run_dir / "solution.png")]
    if cfg.convergence:
        result["convergence"] = dp.convergence_report(system, n_steps, **kwargs)
        if system.state_dim == 2:
            checks = cross_check(system, sol, n_steps, int(cfg.mc_paths), str(cfg.integrator),
                                 int(cfg.seed))
            result["mc_cross_check"] = {"paths": int(cfg.mc_paths), "points": checks,
                                        "max_abs_z": max(abs(c["z"]) for c in checks)}
    result["wall_s"] = time.perf_counter() - t0
    return result
