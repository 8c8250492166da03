"""``pirl evaluate``: a checkpoint's critic and policy against Monte Carlo and the exact DP
(DESIGN 4-5).

For every member, on the 10x10 grid ``x1 = linspace(-1.2, 1.2, 10)``,
``x2 = linspace(-0.9, 0.9, 10)`` (``grid[i][j]`` is the value at ``(x1[j], x2[i])``):

- the critic's estimate ``max_a Q([tau, x], a)`` and the greedy-action map;
- the Monte Carlo safety probability of the critic's greedy policy (``paths`` per start);
- the exact ``Psi*`` (DP, cached) when the system allows it;
- ``mse_critic_vs_mc`` (the paper's Fig. 4a metric), ``mse_critic_vs_exact`` and
  ``mse_policy_mc_vs_exact``, each with the standard error of the MC noise in it (delta
  method: ``SE^2 = sum_i (2 d_i se_i)^2 / n^2``) and the noise floor ``mean(se_i^2)`` that an
  MSE against MC can never go below;
- the policy's grid-mean safety on the 100x100 grid next to ``Psi*``'s, and their difference
  ``optimality_gap_paper100`` (exact minus policy; positive up to MC noise).

Results go to ``evaluation.h5`` beside the checkpoint (atomically) and to a rich table or one
JSON document.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from omegaconf import OmegaConf

from .config import ConfigError, whole_steps
from .critic import Critic
from .montecarlo import grid_mean_se, make_grid, safety_probability, to_grid
from .reference import DEFAULT_CACHE, exact_solution
from .regret import regret_decomposition
from .storage import atomic_h5, stamp

EVAL_FORMAT = "pirl-evaluation"
SETTINGS = {"tau": None, "paths": 1000, "paths_paper100": 100, "seed": 0,
            "integrator": "euler", "mc": True, "exact": True, "cache_dir": DEFAULT_CACHE,
            "regret_paths": 0}
SUMMARY_KEYS = ("critic_mean", "policy_mc_mean", "exact_mean", "mse_critic_vs_mc",
                "mse_critic_vs_mc_se", "mse_critic_vs_exact", "mse_policy_mc_vs_exact",
                "mse_policy_mc_vs_exact_se", "policy_mc_mean_paper100",
                "policy_mc_mean_paper100_se", "exact_mean_paper100", "optimality_gap_paper100",
                "regret_sum", "regret_sum_se")


def parse_settings(args: list[str]) -> dict:
    """``key=value`` strings -> settings dict; unknown keys and bad values are ConfigErrors."""
    out = dict(SETTINGS)
    for a in args:
        if "=" not in a:
            raise ConfigError(f"unexpected argument {a!r}; settings are key=value "
                              f"(keys: {', '.join(SETTINGS)})")
        key, val = a.split("=", 1)
        if key not in SETTINGS:
            raise ConfigError(f"unknown setting {key!r}; allowed: {', '.join(SETTINGS)}")
        try:
            out[key] = OmegaConf.create({key: val})[key] if val else None
        except Exception:
            raise ConfigError(f"{key}={val!r} cannot be parsed") from None
    casts = {"tau": float, "paths": int, "paths_paper100": int, "seed": int,
             "integrator": str, "mc": bool, "exact": bool, "cache_dir": str,
             "regret_paths": int}
    for key, cast in casts.items():
        if out[key] is None:
            continue
        if cast is bool and not isinstance(out[key], bool):
            raise ConfigError(f"{key}={out[key]!r} is invalid: use true or false")
        try:
            out[key] = cast(out[key])
        except (TypeError, ValueError):
            raise ConfigError(f"{key}={out[key]!r} is invalid: need a {cast.__name__}") from None
    for key in ("paths", "paths_paper100"):
        if out[key] < 1:
            raise ConfigError(f"{key}={out[key]} is invalid: need at least 1 path per start")
    if out["regret_paths"] < 0:
        raise ConfigError(f"regret_paths={out['regret_paths']} is invalid: need 0 (off) or "
                          f"the number of paths per start of the regret decomposition")
    return out


def mse_with_se(est: np.ndarray, mc: np.ndarray, se: np.ndarray) -> tuple[float, float, float]:
    """``(mean (est - mc)^2, its MC standard error, noise floor mean(se^2))``."""
    d = (est - mc).ravel()
    se = se.ravel()
    return (float(np.mean(d**2)), float(np.sqrt(np.sum((2 * d * se) ** 2)) / d.size),
            float(np.mean(se**2)))


def evaluate_checkpoint(checkpoint: str | Path, tau: float | None = None, paths: int = 1000,
                        paths_paper100: int = 100, seed: int = 0, integrator: str = "euler",
                        mc: bool = True, exact: bool = True,
                        cache_dir: str = DEFAULT_CACHE, regret_paths: int = 0) -> dict:
    """Evaluate every member of ``checkpoint``; write ``evaluation.h5``; return the results.

    ``regret_paths > 0`` adds the regret decomposition of each member's greedy policy on the
    100x100 grid (:mod:`pirl_cli.regret`; Euler and an exact solution needed): where, in steps
    to go, the policy's gap to ``Psi*`` arises.
    """
    critic = Critic.load(checkpoint)
    system = critic.system
    tau = float(critic.cfg.tau) if tau is None else float(tau)
    if not tau > 0:
        raise ConfigError(f"tau={tau!r} is invalid: the outlook horizon must be > 0")
    n_steps = whole_steps(tau, system.dt, "tau")
    x1, x2, starts = make_grid("eval10")
    with torch.no_grad():
        q = critic.q(tau, starts)  # [K, B, A]
    value = q.max(dim=-1).values
    greedy = q.argmax(dim=-1)
    actions = system.actions[:, 0].numpy()
    sol = None
    if exact and system.state_dim <= 3:
        try:
            sol = exact_solution(system, n_steps, integrator, cache_dir)
        except (ValueError, NotImplementedError) as exc:  # e.g. a safe set DP cannot grid
            exact_note = f"no exact solution: {exc}"
        else:
            exact_note = "dp"
    else:
        exact_note = "not requested" if not exact else "state dimension > 3"
    exact_grid = sol.grid_values("eval10", n_steps) if sol is not None else None
    exact_mean100 = sol.grid_mean("paper100", n_steps) if sol is not None else None
    gen = torch.Generator().manual_seed(seed)
    p100_starts = make_grid("paper100")[2]
    members = []
    for k in range(critic.K):
        grid = to_grid(value[k].double(), x1, x2)
        m = {
            "member": k,
            "seed": critic.seeds[k],
            "episodes": int(critic.episodes[k]),
            "critic_grid": grid.tolist(),
            "critic_mean": float(grid.mean()),
            "greedy_action_grid": actions[to_grid(greedy[k], x1, x2)].tolist(),
        }
        if exact_grid is not None:
            m["exact_grid"] = exact_grid.tolist()
            m["exact_mean"] = float(exact_grid.mean())
            m["mse_critic_vs_exact"] = float(np.mean((grid - exact_grid) ** 2))
            m["exact_mean_paper100"] = exact_mean100
        if mc:
            pol = critic.policy(k)
            p, se = safety_probability(system, pol, starts, n_steps, paths,
                                       integrator=integrator, generator=gen)
            pg, seg = to_grid(p, x1, x2), to_grid(se, x1, x2)
            m["policy_mc_grid"] = pg.tolist()
            m["policy_mc_se_grid"] = seg.tolist()
            m["policy_mc_mean"] = float(pg.mean())
            (m["mse_critic_vs_mc"], m["mse_critic_vs_mc_se"],
             m["mc_noise_floor"]) = mse_with_se(grid, pg, seg)
            p100, se100 = safety_probability(system, pol, p100_starts, n_steps, paths_paper100,
                                             integrator=integrator, generator=gen)
            m["policy_mc_mean_paper100"] = float(p100.mean())
            m["policy_mc_mean_paper100_se"] = grid_mean_se(se100)
            if exact_grid is not None:
                (m["mse_policy_mc_vs_exact"], m["mse_policy_mc_vs_exact_se"],
                 _) = mse_with_se(pg, exact_grid, seg)
                m["optimality_gap_paper100"] = exact_mean100 - m["policy_mc_mean_paper100"]
        if regret_paths > 0 and sol is not None and integrator == "euler":
            per_step, _, rse = regret_decomposition(system, critic.policy(k), sol,
                                                    p100_starts, regret_paths, generator=gen)
            m["regret_by_step"] = per_step.tolist()  # index k: N - k steps to go
            m["regret_sum"] = float(per_step.sum())
            m["regret_sum_se"] = rse
        members.append(m)
    result = {
        "checkpoint": str(checkpoint),
        "system": system.name,
        "tau": tau,
        "n_steps": n_steps,
        "integrator": integrator,
        "paths": paths if mc else 0,
        "paths_paper100": paths_paper100 if mc else 0,
        "exact": exact_note,
        "x1": x1.tolist(),
        "x2": x2.tolist(),
    }
    if critic.K == 1:
        result.update(members[0])
    else:
        result["members"] = members
    out = Path(checkpoint).with_name("evaluation.h5")
    with atomic_h5(out) as f:
        stamp(f, EVAL_FORMAT, OmegaConf.to_yaml(critic.cfg))
        for key in ("checkpoint", "tau", "integrator", "paths", "paths_paper100", "exact"):
            f.attrs[key] = result[key]
        f.create_dataset("x1", data=x1, track_times=False)
        f.create_dataset("x2", data=x2, track_times=False)
        f.create_dataset("seeds", data=np.asarray(critic.seeds), track_times=False)
        for key in ("critic_grid", "greedy_action_grid", "policy_mc_grid", "policy_mc_se_grid",
                    "exact_grid", "regret_by_step"):
            if key in members[0]:
                f.create_dataset(key, data=np.stack([m[key] for m in members]),
                                 track_times=False)
        g = f.create_group("summary")  # one value per member, read by `pirl compare`
        for key in SUMMARY_KEYS:
            if key in members[0]:
                g.create_dataset(key, data=np.asarray([m[key] for m in members], dtype=float),
                                 track_times=False)
    result["evaluation_file"] = str(out)
    return result


def print_evaluation(result: dict) -> None:
    """A rich table: one row per member."""
    from rich.console import Console
    from rich.table import Table

    members = result.get("members") or [result]
    table = Table(title=f"pirl evaluate: {result['system']}, tau={result['tau']}, "
                        f"{result['integrator']}, 10x10 grid (MC {result['paths']} paths), "
                        f"100x100 grid (MC {result['paths_paper100']} paths)")
    cols = [("member", "member", "{}"), ("seed", "seed", "{}"),
            ("critic mean", "critic_mean", "{:.4f}"),
            ("policy MC mean", "policy_mc_mean", "{:.4f}"),
            ("exact mean", "exact_mean", "{:.4f}"),
            ("MSE critic-MC", "mse_critic_vs_mc", "{:.2e}"),
            ("MSE critic-exact", "mse_critic_vs_exact", "{:.2e}"),
            ("MSE MC-exact", "mse_policy_mc_vs_exact", "{:.2e}"),
            ("policy 100x100", "policy_mc_mean_paper100", "{:.4f}"),
            ("exact 100x100", "exact_mean_paper100", "{:.4f}"),
            ("gap 100x100", "optimality_gap_paper100", "{:+.4f}"),
            ("gap by regret", "regret_sum", "{:+.4f}")]
    # one row per metric, one column per member: fits a terminal for up to ~8 members
    table.add_column("metric")
    for m in members:
        table.add_column(f"member {m['member']} (seed {m['seed']})", justify="right")
    for head, key, fmt in cols[2:]:
        table.add_row(head, *[fmt.format(m[key]) if key in m else "—" for m in members])
    console = Console()
    console.print(table)
    m0 = members[0]
    if "mse_critic_vs_mc_se" in m0:
        console.print(f"MC standard errors (member 0): MSE critic-MC +- "
                      f"{m0['mse_critic_vs_mc_se']:.1e} (noise floor {m0['mc_noise_floor']:.1e})"
                      f"; policy 100x100 mean +- {m0['policy_mc_mean_paper100_se']:.1e}")
    console.print(f"exact: {result['exact']}; written: {result['evaluation_file']}")
