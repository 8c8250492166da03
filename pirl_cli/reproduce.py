"""``pirl reproduce``: the paper's Figures 1-4 from our code, with a report (DESIGN 4).

Runs two Hydra sweeps through the real CLI (``pirl train -m +experiment=fig4`` and
``+experiment=baselines``: PIRL and PIRL-lambda=0 at tau_D in {1, 1.5, 2}, original DQN and
reward shaping at tau_D = 2; 8 seeds each as one ensemble per setting, the joblib launcher on
both cores), evaluates every member against Monte Carlo and the exact DP solution, and writes
into the output folder:

- ``fig1_safety_maps.png``: Psi(tau=2) of the nominal controller, of a learned PIRL policy and
  the exact optimum Psi*, on the 100x100 grid;
- ``fig2_learning_curves.png``: episode return (moving mean, window 500), mean +- std over
  seeds, for original DQN, PIRL lambda=0 and PIRL (tau_D = 2);
- ``fig3_safety_after_episodes.png``: the learned policy's safety (grid mean of its MC safety
  probability on the 100x100 grid) after 500 / 1000 / 1500 episodes;
- ``fig4a_mse.png`` (critic vs MC, and critic vs exact) and ``fig4b_unsafe.png``;
- ``REPORT.md`` with every table, the targets met or missed, settings, wall time, hardware;
- ``reproduction.h5`` with the numbers behind the figures.

Fig. 2 and Fig. 3 take their PIRL curves from the fig4 sweep's tau_D = 2 runs (the same
settings), so no setting is trained twice.
"""

from __future__ import annotations

import json
import os
import platform
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from .compare import moving_mean

FIG3_EPISODES = (500, 1000, 1500)
TARGETS = {"mse_critic_vs_mc": 0.005, "mse_critic_vs_exact": 0.003, "gap": 0.002}


@dataclass
class Settings:
    out: Path
    seeds: int = 8
    episodes: int = 5000
    snapshots: tuple[int, ...] = FIG3_EPISODES
    paths: int = 1000
    paths_paper100: int = 100
    paths_maps: int = 1000
    n_jobs: int = 2
    window: int = 500
    regret_paths: int = 2  # paths per start of the PIRL policies' regret decomposition
    extra: tuple[str, ...] = ()

    @classmethod
    def quick(cls, out: Path) -> Settings:
        return cls(out=out, seeds=2, episodes=300, snapshots=(100, 200, 300), paths=200,
                   paths_paper100=20, paths_maps=100, window=50, regret_paths=1)


def _log(msg: str) -> None:
    print(f"[reproduce] {msg}", file=sys.stderr, flush=True)


def run_sweep(name: str, s: Settings) -> list[dict]:
    """``pirl train -m +experiment=NAME`` in a subprocess; the per-run JSON documents."""
    sweep_dir = s.out / "runs" / name
    cmd = [sys.executable, "-m", "pirl_cli", "train", "-m", f"+experiment={name}",
           f"episodes={s.episodes}", f"num_seeds={s.seeds}",
           f"snapshots=[{','.join(map(str, s.snapshots))}]",
           f"hydra.launcher.n_jobs={s.n_jobs}", f"hydra.sweep.dir={sweep_dir}", *s.extra,
           "--json"]
    _log(" ".join(cmd[2:]))
    p = subprocess.run(cmd, capture_output=True, text=True)
    if p.returncode != 0:
        raise RuntimeError(f"sweep {name} failed (exit {p.returncode}): "
                           f"{p.stderr.strip().splitlines()[-1:]}")
    return json.loads(p.stdout)["runs"]


def _setting(run: dict) -> tuple[str, float]:
    from omegaconf import OmegaConf

    cfg = OmegaConf.load(Path(run["run_dir"]) / ".hydra" / "config.yaml")
    return str(cfg.algorithm.name), float(cfg.tau_D)


def _evaluate(ckpt: str, paths: int, paths_paper100: int, regret_paths: int = 0) -> dict:
    torch.set_num_threads(1)
    from .evaluate import evaluate_checkpoint

    return evaluate_checkpoint(ckpt, paths=paths, paths_paper100=paths_paper100,
                               regret_paths=regret_paths)


def _snapshot_safety(ckpt: str, paths: int) -> list[float]:
    """Grid mean (100x100) of each member's greedy-policy MC safety probability."""
    torch.set_num_threads(1)
    from .critic import Critic
    from .montecarlo import make_grid, safety_probability

    critic = Critic.load(ckpt)
    n = round(float(critic.cfg.tau) / critic.system.dt)
    starts = make_grid("paper100")[2]
    gen = torch.Generator().manual_seed(0)
    return [float(safety_probability(critic.system, critic.policy(k), starts, n, paths,
                                     generator=gen)[0].mean()) for k in range(critic.K)]


def _members(ev: dict) -> list[dict]:
    return ev.get("members") or [ev]


def _ms(v) -> str:
    v = np.asarray(v, dtype=float)
    return f"{v.mean():.4g} ± {v.std():.2g}"


def reproduce(s: Settings) -> dict:
    from joblib import Parallel, delayed

    t0 = time.perf_counter()
    s.out.mkdir(parents=True, exist_ok=True)
    runs = run_sweep("fig4", s) + run_sweep("baselines", s)
    bad = [r for r in runs if "error" in r]
    if bad:
        raise RuntimeError(f"{len(bad)} runs failed, first: {bad[0]['error']}")
    t_train = time.perf_counter() - t0
    by_setting = {_setting(r): r for r in runs}
    _log(f"trained {len(runs)} settings x {s.seeds} seeds in {t_train:.0f} s; evaluating")
    # the exact solution first (cached), so parallel evaluations do not race to compute it
    from .reference import exact_solution
    from .systems import Beard

    system = Beard()
    sol = exact_solution(system, 20)
    keys = sorted(by_setting)
    evals = Parallel(n_jobs=s.n_jobs, batch_size=1)(
        delayed(_evaluate)(by_setting[k]["checkpoint"], s.paths, s.paths_paper100,
                           s.regret_paths if k[0] == "pirl" else 0)
        for k in keys)
    evals = dict(zip(keys, evals, strict=True))
    fig3_keys = [("dqn", 2.0), ("reward_shaping", 2.0), ("pirl", 2.0)]
    snap_jobs = [(k, e) for k in fig3_keys for e in s.snapshots]
    snaps = Parallel(n_jobs=s.n_jobs, batch_size=1)(
        delayed(_snapshot_safety)(str(Path(by_setting[k]["run_dir"]) / f"checkpoint_ep{e}.h5"),
                                  s.paths_paper100) for k, e in snap_jobs)
    snaps = dict(zip(snap_jobs, snaps, strict=True))
    t_eval = time.perf_counter() - t0 - t_train
    _log(f"evaluated in {t_eval:.0f} s; figures")
    maps = _fig1_maps(system, sol, by_setting[("pirl", 2.0)]["checkpoint"], s)
    tables = _tables(by_setting, evals, snaps, s)
    figs = _figures(s, by_setting, evals, snaps, maps, tables)
    wall = time.perf_counter() - t0
    report = _report(s, tables, figs, wall, t_train, t_eval, sol)
    _save_h5(s.out / "reproduction.h5", tables, maps)
    return {"out": str(s.out), "wall_s": wall, "train_s": t_train, "eval_s": t_eval,
            "report": str(report), "figures": figs, "targets": tables["targets"]}


def _fig1_maps(system, sol, ckpt: str, s: Settings) -> dict:
    from .critic import Critic
    from .montecarlo import GRIDS, make_grid, nominal_policy, safety_probability

    x1, x2, starts = make_grid("paper100")
    gen = torch.Generator().manual_seed(0)
    # rk4 with 4 substeps of dt/4: the map agrees with 10 substeps to MC noise (measured:
    # grid means 0.4810 vs 0.4806 at 100 paths) at a fraction of the cost
    nominal = {integ: safety_probability(system, nominal_policy(system), starts, 20,
                                         s.paths_maps, integrator=integ, substeps=4,
                                         generator=gen)[0]
               for integ in ("euler", "rk4")}
    critic = Critic.load(ckpt)
    learned = safety_probability(critic.system, critic.policy(0), starts, 20, s.paths_maps,
                                 generator=gen)[0]
    shape = (len(GRIDS["paper100"][1]), len(GRIDS["paper100"][0]))
    return {"x1": x1, "x2": x2, "nominal_euler": nominal["euler"].reshape(shape),
            "nominal_rk4": nominal["rk4"].reshape(shape), "learned": learned.reshape(shape),
            "exact": sol.grid_values("paper100", 20)}


def _tables(by_setting, evals, snaps, s: Settings) -> dict:
    fig4 = []
    for algo in ("pirl", "pirl_boundary"):
        for tau_D in (1.0, 1.5, 2.0):
            ms = _members(evals[(algo, tau_D)])
            res = json.loads((Path(by_setting[(algo, tau_D)]["run_dir"]) / "result.json")
                             .read_text())
            fig4.append({
                "algorithm": algo, "tau_D": tau_D, "lam": res["lam"],
                "mse_critic_vs_mc": [m["mse_critic_vs_mc"] for m in ms],
                "mse_critic_vs_mc_se": [m["mse_critic_vs_mc_se"] for m in ms],
                "mse_critic_vs_exact": [m["mse_critic_vs_exact"] for m in ms],
                "gap": [m["optimality_gap_paper100"] for m in ms],
                "policy_mean_paper100": [m["policy_mc_mean_paper100"] for m in ms],
                "unsafe": _unsafe(by_setting[(algo, tau_D)]),
                "regret_by_step": [m["regret_by_step"] for m in ms if "regret_by_step" in m],
                "wall_s": res["wall_s"], "updates": res["updates"],
            })
    fig3 = {a: {e: snaps[((a, 2.0), e)] for e in s.snapshots}
            for a in ("dqn", "reward_shaping", "pirl")}
    exact_mean = _members(evals[("pirl", 2.0)])[0]["exact_mean_paper100"]
    targets = []
    for row in fig4:
        if row["algorithm"] != "pirl":
            continue
        for key in ("mse_critic_vs_mc", "mse_critic_vs_exact"):
            v = float(np.mean(row[key]))
            targets.append({"target": f"{key} <= {TARGETS[key]} (tau_D={row['tau_D']})",
                            "value": v, "met": v <= TARGETS[key]})
        worst = float(np.max(np.abs(row["gap"])))
        targets.append({"target": f"every seed's policy within {TARGETS['gap']} of Psi* on "
                                  f"100x100 (tau_D={row['tau_D']})",
                        "value": worst, "met": worst <= TARGETS["gap"]})
    # PIRL reaches a safety level in fewer episodes than DQN: compare at the first snapshot
    e0 = s.snapshots[0]
    pirl0, dqn0 = float(np.mean(fig3["pirl"][e0])), float(np.mean(fig3["dqn"][e0]))
    targets.append({"target": f"PIRL safer than original DQN after {e0} episodes",
                    "value": pirl0 - dqn0, "met": pirl0 > dqn0})
    u1 = next(r for r in fig4 if r["algorithm"] == "pirl" and r["tau_D"] == 1.0)
    u2 = next(r for r in fig4 if r["algorithm"] == "pirl" and r["tau_D"] == 2.0)
    targets.append({"target": "PIRL: fewer unsafe training episodes at tau_D=1.0 than at 2.0",
                    "value": float(np.mean(u1["unsafe"]) - np.mean(u2["unsafe"])),
                    "met": float(np.mean(u1["unsafe"])) < float(np.mean(u2["unsafe"]))})
    return {"fig4": fig4, "fig3": fig3, "exact_mean_paper100": exact_mean, "targets": targets}


def _unsafe(run: dict) -> list[float]:
    import h5py

    with h5py.File(run["metrics"], "r") as f:
        return np.sum(1.0 - f["episodes/safe"][()], axis=1).tolist()


def _curves(run: dict, window: int) -> tuple[np.ndarray, np.ndarray]:
    import h5py

    with h5py.File(run["metrics"], "r") as f:
        c = moving_mean(f["episodes/return"][()], window)
    return c.mean(0), c.std(0)


def _figures(s: Settings, by_setting, evals, snaps, maps, tables) -> list[str]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = s.out
    paths = []

    def save(fig, name):
        p = out / name
        tmp = out / f".{name}.tmp.png"
        if not fig.get_constrained_layout():
            fig.tight_layout()
        fig.savefig(tmp, dpi=110)
        plt.close(fig)
        os.replace(tmp, p)
        paths.append(str(p))

    # Fig. 1
    fig, axes = plt.subplots(1, 4, figsize=(18, 4), constrained_layout=True)
    ext = [maps["x1"][0], maps["x1"][-1], maps["x2"][0], maps["x2"][-1]]
    for ax, key, title in zip(axes, ("nominal_euler", "nominal_rk4", "learned", "exact"),
                              ("(a) nominal controller (MC, euler)",
                               "(a') nominal controller (MC, rk4 flow)",
                               "(b) learned PIRL policy (MC, euler)",
                               "exact optimum Psi* (DP, euler)"), strict=True):
        im = ax.imshow(maps[key], origin="lower", extent=ext, vmin=0, vmax=1, aspect="auto")
        ax.set_title(title)
        ax.set_xlabel("x1")
        ax.set_ylabel("x2")
        g1, g2 = np.meshgrid(np.linspace(-1.5, 1.5, 15), np.linspace(-1.2, 1.2, 13))
        ax.quiver(g1, g2, -g1**3 - g2, g1 + g2, color="red", alpha=0.6)
    fig.colorbar(im, ax=axes.tolist(), shrink=0.8)
    save(fig, "fig1_safety_maps.png")
    # Fig. 2
    fig, ax = plt.subplots(figsize=(7, 4))
    for key, lab in ((("dqn", 2.0), "original DQN"), (("pirl_boundary", 2.0), "PIRL, lambda=0"),
                     (("pirl", 2.0), "PIRL")):
        m, sd = _curves(by_setting[key], s.window)
        ep = np.arange(1, m.size + 1)
        ax.plot(ep, m, label=lab)
        ax.fill_between(ep, m - sd, m + sd, alpha=0.2)
    ax.set_xlabel("episode")
    ax.set_ylabel(f"return (moving mean, window {s.window})")
    ax.legend()
    save(fig, "fig2_learning_curves.png")
    # Fig. 3
    fig, ax = plt.subplots(figsize=(7, 4))
    width = 0.25
    for i, (a, lab) in enumerate((("dqn", "original DQN"), ("reward_shaping", "reward shaping"),
                                  ("pirl", "PIRL"))):
        vals = [tables["fig3"][a][e] for e in s.snapshots]
        ax.bar(np.arange(len(s.snapshots)) + (i - 1) * width, [np.mean(v) for v in vals],
               width, yerr=[np.std(v) for v in vals], label=lab, capsize=3)
    ax.axhline(tables["exact_mean_paper100"], color="k", ls="--", label="exact optimum")
    ax.set_xticks(range(len(s.snapshots)), [f"{e} episodes" for e in s.snapshots])
    ax.set_ylabel("safety probability (100x100 grid mean)")
    ax.legend(fontsize=8)
    save(fig, "fig3_safety_after_episodes.png")
    # Fig. 4a, 4b
    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    for ax, key, title in ((axes[0], "mse_critic_vs_mc", "critic vs MC of its policy"),
                           (axes[1], "mse_critic_vs_exact", "critic vs exact Psi*")):
        _bars(ax, tables["fig4"], key)
        ax.set_title(f"Fig. 4a: MSE at tau=2, {title}")
        ax.set_yscale("log")
    save(fig, "fig4a_mse.png")
    fig, ax = plt.subplots(figsize=(6, 4))
    _bars(ax, tables["fig4"], "unsafe")
    ax.set_title("Fig. 4b: unsafe episodes during training")
    save(fig, "fig4b_unsafe.png")
    return paths


def _bars(ax, rows, key) -> None:
    width = 0.35
    for i, (algo, lab) in enumerate((("pirl", "with PDE loss"),
                                     ("pirl_boundary", "without PDE loss"))):
        r = [x for x in rows if x["algorithm"] == algo]
        ax.bar(np.arange(len(r)) + (i - 0.5) * width, [np.mean(x[key]) for x in r], width,
               yerr=[np.std(x[key]) for x in r], label=lab, capsize=3)
        ax.set_xticks(range(len(r)), [f"tau_D={x['tau_D']}" for x in r])
    ax.legend(fontsize=8)


def _report(s: Settings, tables, figs, wall, t_train, t_eval, sol) -> Path:
    lines = ["# pirl: reproduction of the paper's Figures 1-4", "",
             f"Wall time: **{wall / 60:.1f} min** (training {t_train / 60:.1f} min, evaluation "
             f"{t_eval / 60:.1f} min) on {platform.machine()} with {os.cpu_count()} cores "
             f"({platform.processor() or platform.platform()}), torch {torch.__version__}.", "",
             f"Settings: {s.seeds} seeds per setting (one ensemble), {s.episodes} episodes, "
             f"tau = 2, Monte Carlo {s.paths} paths per point on the 10x10 grid and "
             f"{s.paths_paper100} on the 100x100 grid, maps with {s.paths_maps} paths; "
             f"integrator euler (the training environment) throughout. Exact Psi* by DP "
             f"({sol.settings['scheme']} scheme, grid {sol.settings['resolution']}): 100x100 "
             f"grid mean {tables['exact_mean_paper100']:.4f}.", "",
             "## Targets", "", "| target | value | met |", "|---|---|---|"]
    for t in tables["targets"]:
        lines.append(f"| {t['target']} | {t['value']:.4g} | {'yes' if t['met'] else 'NO'} |")
    lines += ["", "## Fig. 4a/4b: accuracy at tau = 2 and unsafe training episodes", "",
              "| algorithm | tau_D | lam | MSE critic vs MC | MSE critic vs exact | "
              "policy gap to Psi* (100x100) | unsafe episodes | wall s |",
              "|---|---|---|---|---|---|---|---|"]
    for r in tables["fig4"]:
        lines.append(f"| {r['algorithm']} | {r['tau_D']} | {r['lam']:g} | "
                     f"{_ms(r['mse_critic_vs_mc'])} | {_ms(r['mse_critic_vs_exact'])} | "
                     f"{_ms(r['gap'])} | {_ms(r['unsafe'])} | {r['wall_s']:.0f} |")
    se = np.mean(tables["fig4"][0]["mse_critic_vs_mc_se"])
    lines += ["", "MSE critic vs MC includes the MC noise floor mean(p(1-p)/M); its MC "
              f"standard error per seed is about {se:.1g}."]
    lines += _regret_lines(tables, s)
    lines += ["", "## Fig. 3: policy safety (100x100 grid mean) after E episodes", "",
              "| algorithm | " + " | ".join(f"{e} episodes" for e in s.snapshots) + " |",
              "|---|" + "---|" * len(s.snapshots)]
    for a, row in tables["fig3"].items():
        lines.append(f"| {a} | " + " | ".join(_ms(row[e]) for e in s.snapshots) + " |")
    lines += ["", f"Exact optimum: {tables['exact_mean_paper100']:.4f}.", "", "## Figures", ""]
    lines += [f"![{Path(f).stem}]({Path(f).name})" for f in figs]
    ablation = Path(__file__).resolve().parent.parent / "docs" / "ablation.md"
    if ablation.exists():  # the tuning study behind the default settings (source checkout)
        lines += ["", ablation.read_text().strip()]
    path = s.out / "REPORT.md"
    tmp = s.out / ".REPORT.md.tmp"
    tmp.write_text("\n".join(lines) + "\n")
    os.replace(tmp, path)
    return path


def _regret_lines(tables, s: Settings) -> list[str]:
    """Where the PIRL policies' gap arises, by steps to go (``pirl_cli.regret``)."""
    rows = [r for r in tables["fig4"] if r["algorithm"] == "pirl" and r["regret_by_step"]]
    if not rows:
        return []
    N = len(rows[0]["regret_by_step"][0])
    blocks = [(i, min(i + 5, N)) for i in range(0, N, 5)]  # k = 0.. : N - k steps to go
    heads = [f"n = {N - a}..{N - b + 1}" for a, b in blocks]
    out = ["", "### Where the policy loses: the gap by steps to go", "",
           "The gap splits into the expected regret of the action taken with n steps to go, "
           "along the policy's own paths, against the exact q-values (the performance-difference "
           f"identity, `pirl_cli/regret.py`; {s.regret_paths} paths per start of the 100x100 "
           "grid). Mean over seeds; n = 20 is the first step, at tau = 2.", "",
           "| tau_D | gap (MC) | gap (regret sum) | " + " | ".join(heads) + " |",
           "|---|---|---|" + "---|" * len(blocks)]
    for r in rows:
        reg = np.asarray(r["regret_by_step"])  # [K, N]
        parts = [f"{reg[:, a:b].sum(1).mean():.4f}" for a, b in blocks]
        out.append(f"| {r['tau_D']} | {np.mean(r['gap']):.4f} | {reg.sum(1).mean():.4f} | "
                   + " | ".join(parts) + " |")
    return out


def _save_h5(path: Path, tables: dict, maps: dict) -> None:
    from .storage import atomic_h5, stamp

    with atomic_h5(path) as f:
        stamp(f, "pirl-reproduction", json.dumps(tables["targets"]))
        for k, v in maps.items():
            f.create_dataset(f"fig1/{k}", data=np.asarray(v), track_times=False)
        for r in tables["fig4"]:
            g = f.create_group(f"fig4/{r['algorithm']}_tauD{r['tau_D']}")
            for k in ("mse_critic_vs_mc", "mse_critic_vs_exact", "gap", "unsafe",
                      "regret_by_step"):
                if len(r[k]):
                    g.create_dataset(k, data=np.asarray(r[k]), track_times=False)
        for a, row in tables["fig3"].items():
            for e, v in row.items():
                f.create_dataset(f"fig3/{a}/ep{e}", data=np.asarray(v), track_times=False)
