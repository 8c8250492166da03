"""``pirl reproduce``: the paper's Figures 1-4 from our code, with a report (docs/design.md §4).

Runs two Hydra sweeps through the real CLI (``pirl train -m +experiment=fig4`` and
``+experiment=baselines``: PIRL and PIRL-lambda=0 at tau_D in {1, 1.5, 2}, original DQN and
reward shaping at tau_D = 2; 8 seeds each as one ensemble per setting, the joblib launcher on
both cores unless another launcher is named), evaluates every member and every ensemble
against Monte Carlo and the exact DP solution, and writes figures, ``REPORT.md`` and
``reproduction.h5`` (:mod:`pirl_cli.reports.reproduce_report`) into the output folder.

The seeds are a held-out block, :data:`HELDOUT_SEED` onward: the defaults were tuned on seeds
0-15 (docs/ablation.md), so a report on those would grade the tuning on its own data. The
system and the horizon are those of the runs' checkpoints (all runs of one report must agree:
:func:`runs_setup`). Extra Hydra overrides (``system.sigma=0.3``) go to both sweeps.

Fig. 2 and Fig. 3 take their PIRL curves from the fig4 sweep's tau_D = 2 runs (the same
settings), so no setting is trained twice.
"""

from __future__ import annotations

import json
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from pirl_cli.errors import ConfigError
from pirl_cli.progress import Progress
from pirl_cli.reports.stats import describe

FIG3_EPISODES = (500, 1000, 1500)
TARGETS = {"mse_critic_vs_mc": 0.005, "mse_critic_vs_exact": 0.003, "gap": 0.002}
HELDOUT_SEED = 1000  # the report's seeds are HELDOUT_SEED .. HELDOUT_SEED + seeds - 1


@dataclass
class Settings:
    out: Path
    seeds: int = 8
    seed: int = HELDOUT_SEED
    episodes: int = 5000
    snapshots: tuple[int, ...] = FIG3_EPISODES
    paths: int = 1000
    paths_paper100: int = 100
    paths_maps: int = 1000
    n_jobs: int = 2
    window: int = 500
    regret_paths: int = 2  # paths per start of the PIRL policies' regret decomposition
    launcher: str = "joblib"
    extra: tuple[str, ...] = ()  # Hydra overrides for both sweeps
    progress: Any = None  # pirl_cli.progress: null (a bar on a terminal), true, false

    @property
    def heldout(self) -> bool:
        """Whether the seeds are the held-out block (the report says so)."""
        return self.seed == HELDOUT_SEED

    @classmethod
    def quick(cls, out: Path) -> Settings:
        return cls(out=out, seeds=2, episodes=300, snapshots=(100, 200, 300), paths=200,
                   paths_paper100=20, paths_maps=100, window=50, regret_paths=1)


def _log(msg: str) -> None:
    print(f"[reproduce] {msg}", file=sys.stderr, flush=True)


def sweep_overrides(name: str, s: Settings) -> list[str]:
    """The arguments of one sweep, ``pirl train -m +experiment=NAME ...``."""
    sweep_dir = s.out / "runs" / name
    launch = ([f"hydra.launcher.n_jobs={s.n_jobs}"] if s.launcher == "joblib"
              else [f"hydra/launcher={s.launcher}"])
    return ["-m", f"+experiment={name}",
            f"episodes={s.episodes}", f"num_seeds={s.seeds}", f"seed={s.seed}",
            f"snapshots=[{','.join(map(str, s.snapshots))}]", *launch,
            f"hydra.sweep.dir={sweep_dir}", "overwrite=true", *s.extra]  # a rerun replaces


def run_sweep(name: str, s: Settings) -> list[dict]:
    """Run one sweep through Hydra's launcher (in this process: the training task as a
    function, the jobs where the launcher puts them); the per-run result documents. A bad
    override is a ConfigError (one line) before anything runs."""
    from pirl_cli.jobs.tasks import run_task

    args = sweep_overrides(name, s)
    _log("train " + " ".join(args))
    docs = run_task("train", args)
    bad = [d for d in docs if "error" in d]
    if bad:
        raise RuntimeError(f"sweep {name}: {len(bad)} run(s) failed, first: {bad[0]['error']}")
    return docs


def _setting(run: dict) -> tuple[str, float]:
    from omegaconf import OmegaConf

    cfg = OmegaConf.load(Path(run["run_dir"]) / ".hydra" / "config.yaml")
    return str(cfg.algorithm.name), float(cfg.tau_D)


def runs_setup(runs: list[dict]):
    """``(system, tau, n_steps)`` shared by the runs of one report, from their checkpoints;
    a ConfigError naming the first run that differs from the first (in system or tau)."""
    from pirl_cli.config import whole_steps
    from pirl_cli.jobs.critic import Critic

    first = None
    for run in runs:
        critic = Critic.load(run["checkpoint"])
        this = (critic.system.describe(), float(critic.cfg.tau))
        if first is None:
            first, system = this, critic.system
            where = run["run_dir"]
            continue
        for i, name in ((0, "system"), (1, "tau")):
            if this[i] != first[i]:
                raise ConfigError(
                    f"the runs of one report must share the {name}: {run['run_dir']} has "
                    f"{this[i]}, {where} has {first[i]}")
    if first is None:
        raise ConfigError("no runs to report on")
    tau = first[1]
    return system, tau, whole_steps(tau, system.dt, "tau")


def _evaluate(ckpt: str, paths: int, paths_paper100: int, regret_paths: int = 0) -> dict:
    torch.set_num_threads(1)
    from pirl_cli.jobs.evaluate import evaluate_checkpoint

    return evaluate_checkpoint(ckpt, paths=paths, paths_policy=paths_paper100,
                               regret_paths=regret_paths)


def _snapshot_safety(ckpt: str, paths: int) -> list[float]:
    """Grid mean (100x100) of each member's greedy-policy MC safety probability (the member's
    own stream, the one ``pirl evaluate`` uses for its 100x100 grid)."""
    torch.set_num_threads(1)
    from pirl_cli.jobs.critic import Critic
    from pirl_cli.learn.rng import derived_generator
    from pirl_cli.truth.montecarlo import safety_probability

    critic = Critic.load(ckpt)
    n = round(float(critic.cfg.tau) / critic.system.dt)
    ps = critic.system.eval_set(critic.system.eval_names()[1])
    return [float(safety_probability(
        critic.system, critic.policy(k), ps.starts, n, paths,
        generator=derived_generator("mc", 0, "member", critic.seeds[k], ps.name))[0].mean())
        for k in range(critic.K)]


def _members(ev: dict) -> list[dict]:
    return ev.get("members") or [ev]


def reproduce(s: Settings) -> dict:
    from joblib import Parallel, delayed

    from pirl_cli.jobs.montecarlo import exact_solution
    from pirl_cli.reports.reproduce_report import fig1_maps, save_h5, write_figures, write_report

    t0 = time.perf_counter()
    s.out.mkdir(parents=True, exist_ok=True)
    runs = run_sweep("fig4", s) + run_sweep("baselines", s)
    bad = [r for r in runs if "error" in r]
    if bad:
        raise RuntimeError(f"{len(bad)} runs failed, first: {bad[0]['error']}")
    t_train = time.perf_counter() - t0
    by_setting = {_setting(r): r for r in runs}
    system, tau, n_steps = runs_setup(runs)
    _log(f"trained {len(runs)} settings x {s.seeds} seeds in {t_train:.0f} s; evaluating")
    # the exact solution first (cached), so parallel evaluations do not race to compute it
    keys = sorted(by_setting)
    fig3_keys = [("dqn", 2.0), ("reward_shaping", 2.0), ("pirl", 2.0)]
    snap_jobs = [(k, e) for k in fig3_keys for e in s.snapshots]
    # the campaign's progress (issue 22 item 2): the exact solution, every evaluation, every
    # snapshot's Monte Carlo
    with Progress("reproduce", 1 + len(keys) + len(snap_jobs), setting=s.progress,
                  unit="tasks") as bar:
        sol = exact_solution(system, n_steps)
        bar.advance(info="exact solution")
        evals = {}
        jobs = Parallel(n_jobs=s.n_jobs, batch_size=1, return_as="generator")(
            delayed(_evaluate)(by_setting[k]["checkpoint"], s.paths, s.paths_paper100,
                               s.regret_paths if k[0] == "pirl" else 0)
            for k in keys)
        for k, ev in zip(keys, jobs, strict=True):  # in order, as each finishes
            evals[k] = ev
            bar.advance(info=f"evaluated {k[0]} tau_D={k[1]}")
        snaps = {}
        jobs = Parallel(n_jobs=s.n_jobs, batch_size=1, return_as="generator")(
            delayed(_snapshot_safety)(
                str(Path(by_setting[k]["run_dir"]) / f"checkpoint_ep{e}.h5"),
                s.paths_paper100) for k, e in snap_jobs)
        for (k, e), sn in zip(snap_jobs, jobs, strict=True):
            snaps[(k, e)] = sn
            bar.advance(info=f"snapshot {k[0]} ep{e}")
    t_eval = time.perf_counter() - t0 - t_train
    _log(f"evaluated in {t_eval:.0f} s; figures")
    maps = fig1_maps(system, sol, by_setting[("pirl", 2.0)]["checkpoint"], n_steps,
                     s.paths_maps)
    tables = tables_of(by_setting, evals, snaps, s)
    figs = write_figures(s, by_setting, tables, maps, system)
    wall = time.perf_counter() - t0
    report = write_report(s, tables, figs, wall, t_train, t_eval, sol, tau)
    save_h5(s.out / "reproduction.h5", tables, maps)
    return {"out": str(s.out), "wall_s": wall, "train_s": t_train, "eval_s": t_eval,
            "report": str(report), "figures": figs, "targets": tables["targets"]}


def tables_of(by_setting, evals, snaps, s: Settings) -> dict:
    """The numbers behind the report: Fig. 4a/4b rows (per seed and ensemble), Fig. 3, and the
    targets met or missed."""
    fig4 = []
    for algo in ("pirl", "pirl_boundary"):
        for tau_D in (1.0, 1.5, 2.0):
            ev = evals[(algo, tau_D)]
            ms = _members(ev)
            res = json.loads((Path(by_setting[(algo, tau_D)]["run_dir"]) / "result.json")
                             .read_text())
            ens = ev.get("ensemble", {})
            fig4.append({
                "algorithm": algo, "tau_D": tau_D, "lam": res["lam"],
                "seeds": [m["seed"] for m in ms],
                "mse_critic_vs_mc": [m["mse_critic_vs_mc"] for m in ms],
                "mse_critic_vs_mc_se": [m["mse_critic_vs_mc_se"] for m in ms],
                "mse_critic_vs_exact": [m["mse_critic_vs_exact"] for m in ms],
                "gap": [m["optimality_gap_paper100"] for m in ms],
                "gap_se": [m["policy_mc_mean_paper100_se"] for m in ms],
                "policy_mean_paper100": [m["policy_mc_mean_paper100"] for m in ms],
                "unsafe": _unsafe(by_setting[(algo, tau_D)]),
                "regret_by_step": [m["regret_by_step"] for m in ms if "regret_by_step" in m],
                "ensemble": {k: ens[v] for k, v in (
                    ("mse_critic_vs_mc", "mse_critic_vs_mc"),
                    ("mse_critic_vs_exact", "mse_critic_vs_exact"),
                    ("gap", "optimality_gap_paper100"), ("band_coverage", "band_coverage"))
                    if v in ens},
                "calibration": ens.get("calibration"),
                "wall_s": res["wall_s"], "updates": res["updates"],
            })
    fig3 = {a: {e: snaps[((a, 2.0), e)] for e in s.snapshots}
            for a in ("dqn", "reward_shaping", "pirl")}
    exact_mean = _members(evals[("pirl", 2.0)])[0]["exact_mean_paper100"]
    return {"fig4": fig4, "fig3": fig3, "exact_mean_paper100": exact_mean,
            "targets": targets(fig4, fig3, s)}


def targets(fig4: list[dict], fig3: dict, s: Settings) -> list[dict]:
    out = []
    for row in fig4:
        if row["algorithm"] != "pirl":
            continue
        t = row["tau_D"]
        for key in ("mse_critic_vs_mc", "mse_critic_vs_exact"):
            v = describe(row[key])["mean"]
            out.append({"target": f"{key} <= {TARGETS[key]} (tau_D={t}, mean over seeds)",
                        "value": v, "met": v <= TARGETS[key]})
        worst = float(np.max(np.abs(row["gap"])))
        out.append({"target": f"every seed's policy within {TARGETS['gap']} of Psi* on "
                              f"100x100 (tau_D={t})", "value": worst,
                    "met": worst <= TARGETS["gap"]})
        ens = row["ensemble"]
        if "gap" in ens:
            out.append({"target": f"ensemble policy within {TARGETS['gap']} of Psi* on "
                                  f"100x100 (tau_D={t})", "value": abs(ens["gap"]),
                        "met": abs(ens["gap"]) <= TARGETS["gap"]})
        if "mse_critic_vs_exact" in ens:
            avg = describe(row["mse_critic_vs_exact"])["mean"]
            out.append({"target": f"ensemble critic's MSE vs exact below the average "
                                  f"member's (tau_D={t})",
                        "value": ens["mse_critic_vs_exact"] - avg,
                        "met": ens["mse_critic_vs_exact"] < avg})
    # PIRL reaches a safety level in fewer episodes than DQN: compare at the first snapshot
    e0 = s.snapshots[0]
    pirl0, dqn0 = float(np.mean(fig3["pirl"][e0])), float(np.mean(fig3["dqn"][e0]))
    out.append({"target": f"PIRL safer than original DQN after {e0} episodes",
                "value": pirl0 - dqn0, "met": pirl0 > dqn0})
    u1 = next(r for r in fig4 if r["algorithm"] == "pirl" and r["tau_D"] == 1.0)
    u2 = next(r for r in fig4 if r["algorithm"] == "pirl" and r["tau_D"] == 2.0)
    out.append({"target": "PIRL: fewer unsafe training episodes at tau_D=1.0 than at 2.0",
                "value": float(np.mean(u1["unsafe"]) - np.mean(u2["unsafe"])),
                "met": float(np.mean(u1["unsafe"])) < float(np.mean(u2["unsafe"]))})
    return out


def _unsafe(run: dict) -> list[float]:
    from pirl_cli.storage import read_metrics

    table, counts = read_metrics(run["metrics"])
    return [float(counts[k] - np.sum(table["safe"][k, :counts[k]])) for k in range(len(counts))]
