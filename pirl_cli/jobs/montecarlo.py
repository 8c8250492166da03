"""The ``pirl montecarlo`` job (docs/design.md §4), and the cached exact solution that ``pirl
evaluate`` compares against (``pirl solve``'s job is :mod:`pirl_cli.jobs.solve`).

The numerics live in :mod:`pirl_cli.truth.montecarlo` and :mod:`pirl_cli.truth.dp` (which depend on
systems only); this module turns a config into those calls, writes the result files and returns the
JSON-able summary.
"""

from __future__ import annotations

import logging
import time
from pathlib import Path

import numpy as np
import torch
from omegaconf import DictConfig, OmegaConf

from pirl_cli.config import ConfigError, whole_steps
from pirl_cli.learn.rng import derived_generator
from pirl_cli.progress import Progress
from pirl_cli.storage import atomic_h5, stamp
from pirl_cli.systems.build import build_system
from pirl_cli.systems.evalsets import mean_se
from pirl_cli.truth import dp, montecarlo

log = logging.getLogger("pirl")  # Hydra's job logging: stderr and montecarlo.log

MC_FORMAT = "pirl-montecarlo"
BATCH_PATHS = 2**20  # paths simulated at once: bounds the memory of any job (chunks)
MC_BYTES_PER_COORD = 64  # bytes per coordinate and path of one batch (8 float64 temporaries)
PILOT_PATHS = 2**14  # paths of the time estimate's pilot (2% of the default job: 10^6 paths)
PILOT_SEED = 2**31 - 1  # the pilot's own generator
POLICIES = ("nominal", "checkpoint", "optimal", "constant", "random")
DEFAULT_CACHE = "outputs/.cache/dp"  # unless $PIRL_CACHE_DIR names another (cluster scratch)
CACHE_ENV = "PIRL_CACHE_DIR"


def cache_dir(given: str | Path | None = None) -> Path:
    """Where DP solutions are cached: ``given``, else ``$PIRL_CACHE_DIR``, else
    :data:`DEFAULT_CACHE` (relative to the working directory)."""
    import os

    return Path(given or os.environ.get(CACHE_ENV) or DEFAULT_CACHE)


def set_threads(cfg: DictConfig) -> None:
    """``torch.set_num_threads(cfg.threads)`` where the job's config sets it (checked)."""
    if cfg.get("threads") is not None:
        if int(cfg.threads) < 1:
            raise ConfigError(f"threads={cfg.threads!r} is invalid: need a positive integer")
        torch.set_num_threads(int(cfg.threads))


def _reference_system(system, integrator: str, control_levels: int | None):
    """The system whose DP is the exact reference: ``system``, or with a grid of
    ``control_levels`` values per control input (ConfigErrors, one line, for bad values)."""
    if integrator not in dp.INTEGRATORS:
        raise ConfigError(f"integrator={integrator!r} is invalid: use one of "
                          f"{', '.join(dp.INTEGRATORS)}")
    if control_levels is not None:
        try:
            return dp.with_control_grid(system, control_levels)
        except ValueError as exc:
            raise ConfigError(str(exc)) from None
    return system


def exact_solution(system, n_steps: int, integrator: str = "euler",
                   cache: str | Path | None = None, use_cache: bool = True,
                   progress=None, control_levels: int | None = None) -> dp.DPSolution:
    """``Psi*`` of the discrete-time chain by DP, cached by its settings; ``control_levels=L``:
    over a grid of ``L`` values per control input over the control box (``pirl solve
    control_levels=L``; the solution's system and greedy policy then carry that grid)."""
    system = _reference_system(system, integrator, control_levels)
    if use_cache:
        return dp.solve_cached(system, n_steps, cache_dir=cache_dir(cache), integrator=integrator,
                               progress=progress)
    return dp.solve(system, n_steps, integrator=integrator, progress=progress)


def exact_values(system, n_steps: int, sets: dict, integrator: str = "euler",
                 cache: str | Path | None = None, control_levels: int | None = None,
                 progress=None) -> tuple[dict, dp.DPSolution | None]:
    """``Psi*`` (:func:`exact_solution`'s) at the start states of named sets, ``{name:
    starts}``, read from the value cache beside the cached solution where it holds them
    (:func:`pirl_cli.truth.dp.storage.values_cached`): ``({name: values [S]}, the solution or
    None where it was not read)``."""
    from pirl_cli.truth.dp.storage import values_cached

    system = _reference_system(system, integrator, control_levels)
    return values_cached(system, n_steps, sets, cache_dir=cache_dir(cache),
                         integrator=integrator, progress=progress)


def set_from_cfg(cfg: DictConfig, system):
    """The start states of ``pirl montecarlo``: ``grid=NAME`` an evaluation set of the system
    (default: its policy set), ``grid=custom`` a grid over ``box`` (one ``[lo, hi]`` or fixed
    number per coordinate) with ``resolution`` points per varying coordinate."""
    from pirl_cli.systems.evalsets import custom_grid

    if cfg.grid == "custom":
        if cfg.box is None or cfg.resolution is None:
            raise ConfigError("grid=custom needs box=[[lo,hi],...] (one [lo,hi] or number per "
                              "coordinate) and resolution=N (or one per varying coordinate)")
        res = cfg.resolution if isinstance(cfg.resolution, int) else \
            OmegaConf.to_container(cfg.resolution)
        try:
            return custom_grid(OmegaConf.to_container(cfg.box), res, system.state_dim)
        except (ValueError, TypeError) as exc:
            raise ConfigError(f"grid=custom: {exc}") from None
    try:
        return system.eval_set(cfg.grid or system.eval_names()[1])
    except ValueError as exc:
        raise ConfigError(f"grid={cfg.grid}: {exc} (or grid=custom)") from None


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
    levels = cfg.get("control_levels")
    if levels is not None and cfg.policy != "optimal":
        raise ConfigError(f"control_levels={levels!r} applies to policy=optimal only (the DP "
                          f"over a control grid); drop it for policy={cfg.policy}")
    if cfg.policy == "checkpoint":
        from pirl_cli.jobs.critic import FORWARDS, Critic
        from pirl_cli.jobs.ensemble_rules import rank_setting, td3_policy_setting

        if not cfg.checkpoint:
            raise ConfigError("policy=checkpoint needs checkpoint=PATH (a checkpoint.h5)")
        critic = Critic.load(cfg.checkpoint)
        if critic.family == "td3":
            critic.ensemble_rank = rank_setting(cfg.get("ensemble_rank"))
            critic.td3_policy = td3_policy_setting(cfg.get("td3_policy"), critic.td3_policy)
        requested = build_system(cfg.system)
        if _explicit_system(overrides) and requested.describe() != critic.system.describe():
            raise ConfigError(
                f"checkpoint={cfg.checkpoint} was trained on system {critic.system.name!r} "
                f"({critic.system.describe()}), not the requested {requested.describe()}; drop "
                f"the system override")
        member = cfg.get("member")
        forward = str(cfg.get("policy_forward", "fast"))
        if forward not in FORWARDS:
            raise ConfigError(f"policy_forward={forward!r} is invalid: use one of "
                              f"{', '.join(FORWARDS)}")
        # the streams are keyed on the resolved set's name (grid=null: the policy set), as in
        # `pirl evaluate`: the same set gives the same numbers
        grid = set_from_cfg(cfg, critic.system).name
        if member == "ensemble":
            return critic.system, [(f"ensemble of {critic.K} (seeds {critic.seeds})",
                                    critic.policy("ensemble", forward),
                                    derived_generator("mc", int(cfg.seed), "ensemble",
                                                      *critic.seeds, grid))]
        if member is not None and (not isinstance(member, int) or not 0 <= member < critic.K):
            raise ConfigError(f"member={member!r} is invalid: use null (every member), 0.."
                              f"{critic.K - 1} or ensemble")
        ks = range(critic.K) if member is None else [member]
        # each member its own stream, the one `pirl evaluate` uses on the same named grid
        return critic.system, [(f"member{k} (seed {critic.seeds[k]})", critic.policy(k, forward),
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
    if levels is not None:  # the DP (and its greedy policy) over the control grid
        try:
            system = dp.with_control_grid(system, levels)
        except ValueError as exc:
            raise ConfigError(str(exc)) from None
    sol = exact_solution(system, n, str(cfg.integrator))
    label = "optimal (DP greedy)" if levels is None else \
        f"optimal (DP greedy, {levels} control levels)"
    return system, [(label, sol.policy(), generator)]


def _available_bytes() -> int | None:
    """``MemAvailable`` of /proc/meminfo (None where there is none)."""
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemAvailable:"):
                return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    return None


def mib(n: float) -> str:
    return f"{n / 2**20:,.0f} MiB" if n >= 2**20 else f"{n / 2**10:,.0f} KiB"


def estimate(system, policies: list, starts: torch.Tensor, n_steps: int, paths: int,
             integrator: str, substeps: int) -> dict:
    """The memory and time a Monte Carlo job will take, stated before it starts (issue 22
    item 2); a ConfigError, one line, only if it cannot fit in memory.

    Memory: the start states and per-start counts, plus one batch of ``BATCH_PATHS`` paths
    (state, noise, control and the step's temporaries: ``MC_BYTES_PER_COORD`` bytes per
    coordinate and path, float64). Time: a pilot of at most ``PILOT_PATHS`` paths of the
    first policy from an evenly spread subset of the starts, on a generator of its own (the
    job's streams are untouched), scaled to ``starts x paths`` per policy; paths that leave
    the safe set early make the pilot's rate representative of the whole.
    """
    S, n = int(starts.shape[0]), system.state_dim
    width = n + system.noise_dim + system.control_dim
    batch = min(BATCH_PATHS, S * paths)
    need = S * (n * 8 + 3 * 8) + batch * width * MC_BYTES_PER_COORD
    avail = _available_bytes()
    if avail is not None and need > avail:
        raise ConfigError(f"paths={paths} on {S} start states needs about {mib(need)} "
                          f"(batches of {batch} paths), more than the {mib(avail)} available: "
                          f"use fewer start states (grid=, resolution=)")
    pick = torch.linspace(0, S - 1, min(S, 64)).round().long().unique()
    pilot_paths = max(1, min(paths, PILOT_PATHS // int(pick.numel())))
    pilot_gen = torch.Generator().manual_seed(PILOT_SEED)
    label, policy = policies[0][0], policies[0][1]
    if label == "random":  # that policy draws from the job's generator: a pilot one of its own
        policy = montecarlo.random_policy(system, torch.Generator().manual_seed(PILOT_SEED))
    t0 = time.perf_counter()
    montecarlo.safety_probability(system, policy, starts[pick], n_steps, pilot_paths,
                                  integrator=integrator, substeps=substeps, generator=pilot_gen)
    per_path = (time.perf_counter() - t0) / (int(pick.numel()) * pilot_paths)
    seconds = per_path * S * paths * len(policies)
    from pirl_cli.progress import human

    line = (f"pirl montecarlo: {len(policies)} polic{'y' if len(policies) == 1 else 'ies'} x "
            f"{S} start states x {paths} paths x {n_steps} steps; memory about {mib(need)} "
            f"(batches of {batch} paths), time about {human(seconds)} (a pilot of "
            f"{int(pick.numel()) * pilot_paths} paths)")
    return {"bytes": int(need), "seconds": float(seconds), "line": line}


def result_table(doc: dict) -> str:
    """The plain-text result of ``pirl montecarlo`` (without ``--json``): the estimate per
    policy with its standard error, and where the files are."""
    rows = doc.get("members") or [{"policy": doc["policy"], "mean": doc["mean"],
                                   "se_mean": doc["se_mean"]}]
    sys_ = doc.get("system") or {}
    head = (f"pirl montecarlo: {sys_.get('name', '?')}, tau={doc['tau']} ({doc['n_steps']} "
            f"steps), {doc['paths']} paths per state, {doc['integrator']}, set "
            f"{(doc.get('set') or {}).get('name', '?')}")
    width = max(len("policy"), *(len(r["policy"]) for r in rows))
    lines = [head, f"  {'policy':<{width}}  {'mean Psi':>9}  {'SE':>8}"]
    lines += [f"  {r['policy']:<{width}}  {r['mean']:>9.4f}  {r['se_mean']:>8.2g}" for r in rows]
    lines.append(f"  results: {doc['file']}")
    lines += [f"  figure: {p}" for p in doc.get("figures") or []]
    lines.append(f"  wall time {doc['wall_s']:.1f} s")
    return "\n".join(lines)


def noise_setting(value) -> str:
    """The ``mc_noise`` setting of evaluate and montecarlo (None: the default,
    :data:`pirl_cli.truth.montecarlo.NOISE`), or a one-line ConfigError naming the choices."""
    noise = montecarlo.NOISE if value is None else str(value)
    if noise not in montecarlo.NOISE_DTYPES:
        raise ConfigError(f"mc_noise={noise!r} is invalid: use "
                          f"{' or '.join(montecarlo.NOISE_DTYPES)} (the dtype the Monte Carlo's "
                          f"noise is drawn in)")
    return noise


def run_montecarlo(cfg: DictConfig, run_dir: str | Path, overrides: list[str]) -> dict:
    """The ``pirl montecarlo`` job."""
    t0 = time.perf_counter()
    set_threads(cfg)
    if not float(cfg.tau) > 0:
        raise ConfigError(f"tau={cfg.tau!r} is invalid: the outlook horizon must be > 0")
    if int(cfg.paths) < 1:
        raise ConfigError(f"paths={cfg.paths!r} is invalid: need at least 1 path per start")
    noise = noise_setting(cfg.get("mc_noise"))
    from pirl_cli.jobs.ensemble_rules import rank_setting, td3_policy_setting

    rank = rank_setting(cfg.get("ensemble_rank"))
    if cfg.get("td3_policy") is not None:
        td3_policy_setting(cfg.get("td3_policy"))
    if cfg.integrator not in montecarlo.INTEGRATORS:
        raise ConfigError(f"integrator={cfg.integrator!r} is invalid: use one of "
                          f"{', '.join(montecarlo.INTEGRATORS)}")
    gen = torch.Generator().manual_seed(int(cfg.seed))
    system, policies = policies_from_cfg(cfg, overrides, gen)
    es = set_from_cfg(cfg, system)
    n_steps = whole_steps(float(cfg.tau), system.dt, "tau")
    est = estimate(system, policies, es.starts, n_steps, int(cfg.paths), str(cfg.integrator),
                   int(cfg.substeps))
    log.info(est["line"])
    members = []
    total = len(policies) * int(es.starts.shape[0]) * int(cfg.paths)
    with Progress("montecarlo", total, setting=cfg.get("progress"), unit="paths") as bar:
        for i, (lab, pol, g) in enumerate(policies):
            base = i * int(es.starts.shape[0]) * int(cfg.paths)
            p, se = montecarlo.safety_probability(
                system, pol, es.starts, n_steps, int(cfg.paths), integrator=str(cfg.integrator),
                substeps=int(cfg.substeps), generator=g, batch_size=BATCH_PATHS, noise=noise,
                progress=lambda done, _t, base=base, lab=lab: bar.update(base + done, lab))
            members.append({"policy": lab, "p": p, "se": se, "mean": float(p.mean()),
                            "se_mean": mean_se(se)})
    run_dir = Path(run_dir)
    settings = {"policy": str(cfg.policy), "checkpoint": cfg.checkpoint,
                "member": cfg.get("member"), "tau": float(cfg.tau),
                "n_steps": n_steps, "paths": int(cfg.paths), "seed": int(cfg.seed),
                "integrator": str(cfg.integrator), "substeps": int(cfg.substeps),
                "mc_noise": noise, "ensemble_rank": rank, "td3_policy": cfg.get("td3_policy"),
                "system": system.describe(), "problem": system.problem,
                "set": es.describe()}
    with atomic_h5(run_dir / "montecarlo.h5") as f:
        stamp(f, MC_FORMAT, OmegaConf.to_yaml(cfg))
        f.attrs["settings"] = OmegaConf.to_yaml(OmegaConf.create(settings))
        f.attrs["policies"] = "\n".join(m["policy"] for m in members)
        f.create_dataset("starts", data=es.starts.numpy(), track_times=False)
        for i, a in enumerate(es.axes):
            f.create_dataset(f"axis{i}", data=a, track_times=False)
        f.create_dataset("probability", data=np.stack([es.reshape(m["p"]) for m in members]),
                         track_times=False)
        f.create_dataset("standard_error", data=np.stack([es.reshape(m["se"]) for m in members]),
                         track_times=False)
    figures = []
    if cfg.plot:
        from pirl_cli.plots import plot_on_set

        for k, m in enumerate(members):
            path = run_dir / ("montecarlo.png" if k == 0 else f"montecarlo_member{k}.png")
            fig = plot_on_set(path, es, m["p"], system=system,
                              title=f"{m['policy']}: Psi(tau={cfg.tau}), {cfg.integrator}, "
                                    f"{cfg.paths} paths")
            if fig is not None:
                figures.append(str(fig))
    first = members[0]
    result = {
        "run_dir": str(run_dir), "file": str(run_dir / "montecarlo.h5"), "figures": figures,
        **settings, "mean": first["mean"], "se_mean": first["se_mean"],
        "grid": es.to_json(first["p"]), "wall_s": time.perf_counter() - t0,
    }
    if len(members) > 1:
        result["members"] = [{"policy": m["policy"], "mean": m["mean"], "se_mean": m["se_mean"],
                              "grid": es.to_json(m["p"])} for m in members]
    return result
