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

Every member's Monte Carlo paths come from streams derived from (evaluation seed, the member's
training seed, the grid), so member ``k`` of an ensemble gets exactly the numbers of its
standalone run. For ``K > 1`` the *ensemble* is assessed the same way: its critic is the mean
over members of their estimates ``max_a Q_k``, with the spread (standard deviation, ddof = 1,
and min/max per grid point) as an uncertainty band; its policy is greedy with respect to the
members' mean ``Q``; with the exact solution, a calibration of the bands on the 100x100 grid
(:func:`calibration`, ``calibration.png``).

Results go to ``evaluation.h5`` beside the checkpoint (atomically) and to a rich table or one
JSON document.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
import yaml
from omegaconf import OmegaConf

from .config import ConfigError, whole_steps
from .critic import Critic
from .montecarlo import grid_mean_se, make_grid, safety_probability, to_grid
from .reference import exact_solution
from .regret import regret_decomposition
from .rng import derived_generator
from .storage import atomic_h5, stamp

EVAL_FORMAT = "pirl-evaluation"
SETTINGS = {"tau": None, "paths": 1000, "paths_paper100": 100, "seed": 0,
            "integrator": "euler", "mc": True, "exact": True, "cache_dir": None,
            "regret_paths": 0}
GRID_KEYS = ("critic_grid", "greedy_action_grid", "policy_mc_grid", "policy_mc_se_grid",
             "exact_grid", "regret_by_step")
CALIBRATION_LEVELS = (0.5, 0.68, 0.8, 0.9, 0.95)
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
        try:  # YAML, as on Hydra's command line: true/false, numbers, null
            out[key] = yaml.safe_load(val) if val else None
        except yaml.YAMLError:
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


def _assess(system, policy, critic_grid: np.ndarray, greedy_idx: np.ndarray, *, key: tuple,
            n_steps: int, sol, exact_grid, exact_mean100, grids, paths: int,
            paths_paper100: int, integrator: str, mc: bool, regret_paths: int) -> dict:
    """The numbers of one estimator: a critic grid (10x10), its greedy-action map and its
    greedy policy, against Monte Carlo of that policy and the exact ``Psi*``.

    ``key`` names the estimator's random streams (:func:`pirl_cli.rng.derived_generator`): the
    10x10 and 100x100 Monte Carlo and the regret paths each get their own, so a member's numbers
    depend on nothing but its weights and the evaluation seed.
    """
    (x1, x2, starts), p100_starts = grids
    actions = system.actions[:, 0].numpy()
    m = {
        "critic_grid": critic_grid.tolist(),
        "critic_mean": float(critic_grid.mean()),
        "greedy_action_grid": actions[greedy_idx].tolist(),
    }
    if exact_grid is not None:
        m["exact_grid"] = exact_grid.tolist()
        m["exact_mean"] = float(exact_grid.mean())
        m["mse_critic_vs_exact"] = float(np.mean((critic_grid - exact_grid) ** 2))
        m["exact_mean_paper100"] = exact_mean100
    if mc:
        p, se = safety_probability(system, policy, starts, n_steps, paths,
                                   integrator=integrator,
                                   generator=derived_generator(*key, "eval10"))
        pg, seg = to_grid(p, x1, x2), to_grid(se, x1, x2)
        m["policy_mc_grid"] = pg.tolist()
        m["policy_mc_se_grid"] = seg.tolist()
        m["policy_mc_mean"] = float(pg.mean())
        (m["mse_critic_vs_mc"], m["mse_critic_vs_mc_se"],
         m["mc_noise_floor"]) = mse_with_se(critic_grid, pg, seg)
        p100, se100 = safety_probability(system, policy, p100_starts, n_steps, paths_paper100,
                                         integrator=integrator,
                                         generator=derived_generator(*key, "paper100"))
        m["policy_mc_mean_paper100"] = float(p100.mean())
        m["policy_mc_mean_paper100_se"] = grid_mean_se(se100)
        if exact_grid is not None:
            (m["mse_policy_mc_vs_exact"], m["mse_policy_mc_vs_exact_se"],
             _) = mse_with_se(pg, exact_grid, seg)
            m["optimality_gap_paper100"] = exact_mean100 - m["policy_mc_mean_paper100"]
    if regret_paths > 0 and sol is not None and integrator == "euler":
        per_step, _, rse = regret_decomposition(system, policy, sol, p100_starts, regret_paths,
                                                generator=derived_generator(*key, "regret"))
        m["regret_by_step"] = per_step.tolist()  # index k: N - k steps to go
        m["regret_sum"] = float(per_step.sum())
        m["regret_sum_se"] = rse
    return m


def calibration(values: np.ndarray, exact: np.ndarray, levels=CALIBRATION_LEVELS) -> dict:
    """How often the exact value lies inside the members' uncertainty bands.

    ``values [K, S]`` (members' estimates at S states), ``exact [S]``. Two bands per state:

    - ``[min_k, max_k]``: if the exact value is the median of the members' error distribution
      (unbiased members with symmetric errors), all K estimates fall on one side of it with
      probability ``2 * 2^-K``, so it lies inside with probability ``1 - 2^(1 - K)``
      (``band_nominal``);
    - the Student-t interval of the ensemble mean, ``mean +- t_{K-1, (1 + p) / 2} s / sqrt(K)``
      (``s`` the standard deviation over members, ddof = 1) for each nominal level ``p``: its
      coverage is ``p`` if the members are unbiased, independent, normal estimates; below ``p``
      where they share a bias.
    """
    from scipy.stats import t as student_t

    K = values.shape[0]
    lo, hi = values.min(0), values.max(0)
    mean, sd = values.mean(0), values.std(0, ddof=1)
    cover = []
    for p in levels:
        half = float(student_t.ppf(0.5 * (1.0 + p), K - 1)) * sd / np.sqrt(K)
        cover.append(float(np.mean(np.abs(exact - mean) <= half)))
    return {"levels": list(levels), "coverage": cover,
            "band_coverage": float(np.mean((exact >= lo) & (exact <= hi))),
            "band_nominal": 1.0 - 2.0 ** (1 - K), "points": int(exact.size)}


def evaluate_checkpoint(checkpoint: str | Path, tau: float | None = None, paths: int = 1000,
                        paths_paper100: int = 100, seed: int = 0, integrator: str = "euler",
                        mc: bool = True, exact: bool = True,
                        cache_dir: str | None = None, regret_paths: int = 0) -> dict:
    """Evaluate every member of ``checkpoint`` and, for ``K > 1``, the ensemble; write
    ``evaluation.h5`` (and ``calibration.png``) beside it; return the results.

    ``regret_paths > 0`` adds the regret decomposition of each greedy policy on the 100x100
    grid (:mod:`pirl_cli.regret`; Euler and an exact solution needed): where, in steps to go,
    the policy's gap to ``Psi*`` arises.
    """
    critic = Critic.load(checkpoint)
    system = critic.system
    tau = float(critic.cfg.tau) if tau is None else float(tau)
    if not tau > 0:
        raise ConfigError(f"tau={tau!r} is invalid: the outlook horizon must be > 0")
    n_steps = whole_steps(tau, system.dt, "tau")
    x1, x2, starts = make_grid("eval10")
    p100_starts = make_grid("paper100")[2]
    with torch.no_grad():
        q = critic.q(tau, starts)  # [K, B, A]
    value = q.max(dim=-1).values.double()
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
    common = dict(n_steps=n_steps, sol=sol, exact_grid=exact_grid, exact_mean100=exact_mean100,
                  grids=((x1, x2, starts), p100_starts), paths=paths,
                  paths_paper100=paths_paper100, integrator=integrator, mc=mc,
                  regret_paths=regret_paths)
    members = []
    for k in range(critic.K):
        m = {"member": k, "seed": critic.seeds[k], "episodes": int(critic.episodes[k])}
        m.update(_assess(system, critic.policy(k), to_grid(value[k], x1, x2),
                         to_grid(q[k].argmax(-1), x1, x2),
                         key=("mc", seed, "member", critic.seeds[k]), **common))
        members.append(m)
    ensemble = None
    if critic.K > 1:
        ensemble = _ensemble(critic, system, tau, q, value, starts, p100_starts, seed, sol,
                             n_steps, members, common)
    result = {
        "checkpoint": str(checkpoint),
        "system": system.name,
        "tau": tau,
        "n_steps": n_steps,
        "integrator": integrator,
        "paths": paths if mc else 0,
        "paths_paper100": paths_paper100 if mc else 0,
        "exact": exact_note,
        "seed": seed,
        "x1": x1.tolist(),
        "x2": x2.tolist(),
    }
    if critic.K == 1:
        result.update(members[0])
    else:
        result["members"] = members
        result["ensemble"] = ensemble
    out = Path(checkpoint).with_name("evaluation.h5")
    _write_evaluation(out, critic, result, members, ensemble)
    result["evaluation_file"] = str(out)
    if ensemble is not None and "calibration" in ensemble:
        result["figures"] = [str(plot_calibration(Path(checkpoint).with_name("calibration.png"),
                                                  ensemble["calibration"], critic.K))]
    return result


def _ensemble(critic, system, tau, q, value, starts, p100_starts, seed, sol, n_steps,
              members, common) -> dict:
    """The ensemble as one estimator: the members' mean critic with its spread, and the greedy
    policy of the members' mean Q, assessed exactly like a member (:func:`_assess`)."""
    x1, x2 = common["grids"][0][:2]
    vals = value.numpy()  # [K, B]
    mean_q = q.mean(0)
    e = {"members": critic.K, "seeds": list(critic.seeds)}
    e.update(_assess(system, critic.policy("ensemble"), to_grid(vals.mean(0), x1, x2),
                     to_grid(mean_q.argmax(-1), x1, x2),
                     key=("mc", seed, "ensemble", *critic.seeds), **common))
    e["critic_std_grid"] = to_grid(vals.std(0, ddof=1), x1, x2).tolist()
    e["critic_min_grid"] = to_grid(vals.min(0), x1, x2).tolist()
    e["critic_max_grid"] = to_grid(vals.max(0), x1, x2).tolist()
    e["critic_max_mean_q_grid"] = to_grid(mean_q.max(-1).values.double(), x1, x2).tolist()
    if sol is not None:
        exact10 = np.asarray(e["exact_grid"]).ravel()
        e["band_coverage"] = float(np.mean((exact10 >= vals.min(0)) & (exact10 <= vals.max(0))))
        with torch.no_grad():
            v100 = critic.value(tau, p100_starts).double().numpy()
        e["calibration"] = calibration(v100, sol.value(n_steps, p100_starts).numpy())
    # the average member, next to the ensemble (the "better than a typical member" claim)
    e["member_average"] = {k: float(np.mean([m[k] for m in members])) for k in SUMMARY_KEYS
                           if k in members[0]}
    return e


def _write_evaluation(out: Path, critic, result: dict, members: list[dict],
                      ensemble: dict | None) -> None:
    x1, x2 = np.asarray(result["x1"]), np.asarray(result["x2"])
    with atomic_h5(out) as f:
        stamp(f, EVAL_FORMAT, OmegaConf.to_yaml(critic.cfg))
        for key in ("checkpoint", "tau", "integrator", "paths", "paths_paper100", "exact",
                    "seed"):
            f.attrs[key] = result[key]
        f.create_dataset("x1", data=x1, track_times=False)
        f.create_dataset("x2", data=x2, track_times=False)
        f.create_dataset("seeds", data=np.asarray(critic.seeds), track_times=False)
        for key in GRID_KEYS:
            if key in members[0]:
                f.create_dataset(key, data=np.stack([m[key] for m in members]),
                                 track_times=False)
        g = f.create_group("summary")  # one value per member, read by `pirl compare`
        for key in SUMMARY_KEYS:
            if key in members[0]:
                g.create_dataset(key, data=np.asarray([m[key] for m in members], dtype=float),
                                 track_times=False)
        if ensemble is not None:
            ge = f.create_group("ensemble")
            for key in (*GRID_KEYS, "critic_std_grid", "critic_min_grid", "critic_max_grid",
                        "critic_max_mean_q_grid"):
                if key in ensemble:
                    ge.create_dataset(key, data=np.asarray(ensemble[key]), track_times=False)
            gs = ge.create_group("summary")
            for key in (*SUMMARY_KEYS, "band_coverage"):
                if key in ensemble:
                    gs.create_dataset(key, data=float(ensemble[key]), track_times=False)
            if "calibration" in ensemble:
                c = ensemble["calibration"]
                gc = ge.create_group("calibration")
                for key in ("levels", "coverage"):
                    gc.create_dataset(key, data=np.asarray(c[key]), track_times=False)
                for key in ("band_coverage", "band_nominal", "points"):
                    gc.attrs[key] = c[key]


def plot_calibration(path: Path, cal: dict, K: int) -> Path:
    """Nominal against observed coverage of the ensemble's bands (100x100 grid)."""
    from matplotlib.figure import Figure

    from .plots import save_figure

    fig = Figure(figsize=(4.6, 4.2))
    ax = fig.add_subplot(1, 1, 1)
    ax.plot([0, 1], [0, 1], color="grey", ls="--", lw=1, label="calibrated")
    ax.plot(cal["levels"], cal["coverage"], "o-", label=f"mean ± t·s/√{K}")
    ax.plot([cal["band_nominal"]], [cal["band_coverage"]], "s", color="C3",
            label=f"[min, max] of {K} members")
    ax.set_xlabel("nominal coverage")
    ax.set_ylabel("fraction of grid points with Psi* inside")
    ax.set_xlim(0, 1)
    ax.set_ylim(0, 1)
    ax.set_title(f"ensemble calibration ({cal['points']} points)")
    ax.legend(fontsize=8, loc="upper left")
    return save_figure(fig, path)


def print_evaluation(result: dict) -> None:
    """A rich table: one column per member, then the ensemble (its critic the members' mean,
    its policy greedy on their mean Q)."""
    from rich.console import Console
    from rich.table import Table

    members = result.get("members") or [result]
    ens = result.get("ensemble")
    table = Table(title=f"pirl evaluate: {result['system']}, tau={result['tau']}, "
                        f"{result['integrator']}, 10x10 grid (MC {result['paths']} paths), "
                        f"100x100 grid (MC {result['paths_paper100']} paths)")
    cols = [("critic mean", "critic_mean", "{:.4f}"),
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
    if ens is not None:
        table.add_column("ensemble", justify="right", style="bold")
    for head, key, fmt in cols:
        cells = [fmt.format(m[key]) if key in m else "—" for m in members]
        if ens is not None:
            cells.append(fmt.format(ens[key]) if key in ens else "—")
        table.add_row(head, *cells)
    console = Console()
    console.print(table)
    m0 = members[0]
    if "mse_critic_vs_mc_se" in m0:
        console.print(f"MC standard errors (member 0): MSE critic-MC +- "
                      f"{m0['mse_critic_vs_mc_se']:.1e} (noise floor {m0['mc_noise_floor']:.1e})"
                      f"; policy 100x100 mean +- {m0['policy_mc_mean_paper100_se']:.1e}")
    if ens is not None and "calibration" in ens:
        c = ens["calibration"]
        console.print(f"ensemble band: Psi* inside the members' [min, max] at "
                      f"{c['band_coverage']:.0%} of the 100x100 grid (nominal "
                      f"{c['band_nominal']:.0%}); mean +- t s/sqrt(K) at 90%: "
                      f"{c['coverage'][c['levels'].index(0.9)]:.0%}")
    console.print(f"exact: {result['exact']}; written: {result['evaluation_file']}")
    for f in result.get("figures", []):
        console.print(f"written: {f}")
