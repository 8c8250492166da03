"""The figures, ``REPORT.md`` and ``reproduction.h5`` of ``pirl reproduce`` (its numbers come
from :func:`pirl_cli.reports.reproduce.tables_of`).

- ``fig1_safety_maps.png``: Psi(tau) of the nominal controller (when the system has one), of a
  learned PIRL policy (member 0) and the exact optimum Psi*, on the 100x100 grid, with the
  drift's vector field;
- ``fig2_learning_curves.png``: episode return (moving mean), mean +- std over seeds, for
  original DQN, PIRL lambda=0 and PIRL (tau_D = 2);
- ``fig3_safety_after_episodes.png``: the learned policy's safety (100x100 grid mean of its MC
  safety probability) after each snapshot;
- ``fig4a_mse.png`` (critic vs MC, and critic vs exact; the ensemble as a marker) and
  ``fig4b_unsafe.png``;
- ``REPORT.md``: every table (mean ± std with ddof = 1, median, per seed, the ensemble), the
  targets met or missed, settings, wall time, hardware.
"""

from __future__ import annotations

import json
import os
import platform
from pathlib import Path

import numpy as np
import torch

from pirl_cli.reports.compare import moving_mean
from pirl_cli.reports.stats import describe, mean_std


def fig1_maps(system, sol, ckpt: str, n_steps: int, paths: int) -> dict:
    """Psi(tau) maps on the policy set (the paper's 100x100 grid on beard), in image order
    (``map[i][j]`` at ``(x1[j], x2[i])``) for ``imshow``."""
    from pirl_cli.jobs.critic import Critic
    from pirl_cli.truth.montecarlo import nominal_policy, safety_probability

    ps = system.eval_set(system.eval_names()[1])
    if ps.kind != "grid" or len(ps.axes) != 2:
        raise ValueError(f"Fig. 1 needs a 2-D policy grid; {ps.name!r} is not one")
    starts = ps.starts
    gen = torch.Generator().manual_seed(0)
    image = lambda v: ps.reshape(v).T  # noqa: E731
    maps = {"x1": ps.axes[0], "x2": ps.axes[1]}
    if system.has_nominal:
        # rk4 with 4 substeps of dt/4: the map agrees with 10 substeps to MC noise (measured:
        # grid means 0.4810 vs 0.4806 at 100 paths) at a fraction of the cost
        for integ in ("euler", "rk4"):
            p = safety_probability(system, nominal_policy(system), starts, n_steps, paths,
                                   integrator=integ, substeps=4, generator=gen)[0]
            maps[f"nominal_{integ}"] = image(p)
    critic = Critic.load(ckpt)
    learned = safety_probability(critic.system, critic.policy(0), starts, n_steps, paths,
                                 generator=gen)[0]
    maps["learned"] = image(learned)
    maps["exact"] = image(sol.value(n_steps, starts).double())
    return maps


def _curves(run: dict, window: int) -> tuple[np.ndarray, np.ndarray]:
    from pirl_cli.storage import common_episodes, read_metrics

    table = common_episodes(*read_metrics(run["metrics"]))
    c = moving_mean(table["return"], window)
    return c.mean(0), c.std(0, ddof=1) if c.shape[0] > 1 else np.zeros(c.shape[1])


def write_figures(s, by_setting, tables, maps, system) -> list[str]:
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
    panels = [(k, t) for k, t in (
        ("nominal_euler", "(a) nominal controller (MC, euler)"),
        ("nominal_rk4", "(a') nominal controller (MC, rk4 flow)"),
        ("learned", "(b) learned PIRL policy, member 0 (MC, euler)"),
        ("exact", "exact optimum Psi* (DP, euler)")) if k in maps]
    fig, axes = plt.subplots(1, len(panels), figsize=(4.5 * len(panels), 4),
                             constrained_layout=True)
    ext = [maps["x1"][0], maps["x1"][-1], maps["x2"][0], maps["x2"][-1]]
    g1, g2 = np.meshgrid(np.linspace(ext[0], ext[1], 15), np.linspace(ext[2], ext[3], 13))
    xs = torch.from_numpy(np.stack([g1.ravel(), g2.ravel()], 1))
    f = system.drift(xs, torch.zeros(xs.shape[0], system.control_dim, dtype=xs.dtype)).numpy()
    for ax, (key, title) in zip(np.atleast_1d(axes), panels, strict=True):
        im = ax.imshow(maps[key], origin="lower", extent=ext, vmin=0, vmax=1, aspect="auto")
        ax.set_title(title)
        ax.set_xlabel("x1")
        ax.set_ylabel("x2")
        ax.quiver(g1, g2, f[:, 0].reshape(g1.shape), f[:, 1].reshape(g1.shape), color="red",
                  alpha=0.6)
    fig.colorbar(im, ax=np.atleast_1d(axes).tolist(), shrink=0.8)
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
        vals = [describe(tables["fig3"][a][e]) for e in s.snapshots]
        ax.bar(np.arange(len(s.snapshots)) + (i - 1) * width, [v["mean"] for v in vals],
               width, yerr=[v["std"] for v in vals], label=lab, capsize=3)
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
        pos = np.arange(len(r)) + (i - 0.5) * width
        st = [describe(x[key]) for x in r]
        ax.bar(pos, [v["mean"] for v in st], width, yerr=[v["std"] for v in st], label=lab,
               capsize=3)
        ax.plot(pos, [v["median"] for v in st], "k_", ms=14, label="median" if i else None)
        ens = [x["ensemble"].get(key) for x in r]
        if all(v is not None for v in ens):
            ax.plot(pos, ens, "D", color="C3", ms=5, label="ensemble" if i else None)
        ax.set_xticks(range(len(r)), [f"tau_D={x['tau_D']}" for x in r])
    ax.legend(fontsize=8)


def _g(v: float) -> str:
    return f"{v:.4g}"


def write_report(s, tables, figs, wall, t_train, t_eval, sol, tau: float) -> Path:
    """``REPORT.md`` from the campaign's settings ``s``
    (:class:`pirl_cli.reports.reproduce.Settings`) and its tables and figures."""
    seeds = tables["fig4"][0]["seeds"]
    lines = ["# pirl: reproduction of the paper's Figures 1-4", "",
             f"Wall time: **{wall / 60:.1f} min** (training {t_train / 60:.1f} min, evaluation "
             f"{t_eval / 60:.1f} min) on {platform.machine()} with {os.cpu_count()} cores "
             f"({platform.processor() or platform.platform()}), torch {torch.__version__}.", "",
             f"Settings: {s.seeds} seeds per setting (one ensemble), seeds {seeds[0]}-"
             f"{seeds[-1]}" + (" (held out: the defaults were tuned on seeds 0-15, "
                               "docs/ablation.md)" if s.heldout else "") +
             f", {s.episodes} episodes, tau = {tau:g}, Monte Carlo {s.paths} paths per point on "
             f"the 10x10 grid and {s.paths_paper100} on the 100x100 grid, maps with "
             f"{s.paths_maps} paths; integrator euler (the training environment) throughout. "
             f"Exact Psi* by DP ({sol.settings['scheme']} scheme, grid "
             f"{sol.settings['resolution']}): 100x100 grid mean "
             f"{tables['exact_mean_paper100']:.4f}. Over seeds: mean ± standard deviation "
             f"(ddof = 1) and the median. The ensemble is the K members as one estimator: the "
             f"mean of their critics, and the greedy policy of their mean Q.", "",
             "## Targets", "", "| target | value | met |", "|---|---|---|"]
    for t in tables["targets"]:
        lines.append(f"| {t['target']} | {t['value']:.4g} | {'yes' if t['met'] else 'NO'} |")
    lines += ["", "## Fig. 4a/4b: accuracy at tau = 2 and unsafe training episodes", ""]
    lines += fig4_table(tables["fig4"])
    se = np.mean(tables["fig4"][0]["mse_critic_vs_mc_se"])
    gap_se = np.mean(tables["fig4"][0]["gap_se"])
    lines += ["", "MSE critic vs MC includes the MC noise floor mean(p(1-p)/M); its MC "
              f"standard error per seed is about {se:.1g}. The policy gap is Psi*'s 100x100 "
              f"grid mean minus the policy's ({s.paths_paper100} paths per point: standard "
              f"error about {gap_se:.1g})."]
    lines += ["", "### Per seed", ""] + per_seed_table(tables["fig4"])
    lines += calibration_lines(tables["fig4"])
    lines += _regret_lines(tables, s)
    lines += ["", "## Fig. 3: policy safety (100x100 grid mean) after E episodes", "",
              "| algorithm | " + " | ".join(f"{e} episodes" for e in s.snapshots) + " |",
              "|---|" + "---|" * len(s.snapshots)]
    for a, row in tables["fig3"].items():
        lines.append(f"| {a} | " + " | ".join(mean_std(row[e]) for e in s.snapshots) + " |")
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


FIG4_METRICS = (("MSE critic vs MC", "mse_critic_vs_mc"),
                ("MSE critic vs exact", "mse_critic_vs_exact"),
                ("policy gap to Psi* (100x100)", "gap"))


def fig4_table(rows: list[dict]) -> list[str]:
    """Rows per setting: mean ± std and median over seeds, then the ensemble."""
    out = ["| algorithm | tau_D | lam | estimator | " + " | ".join(h for h, _ in FIG4_METRICS)
           + " | unsafe episodes | wall s |", "|---|---|---|---|" + "---|" * 5]
    for r in rows:
        cells = [f"{mean_std(r[k])} (median {_g(describe(r[k])['median'])})"
                 for _, k in FIG4_METRICS]
        out.append(f"| {r['algorithm']} | {r['tau_D']} | {r['lam']:g} | seeds | "
                   + " | ".join(cells) + f" | {mean_std(r['unsafe'])} | {r['wall_s']:.0f} |")
        if r["ensemble"]:
            cells = [_g(r["ensemble"][k]) if k in r["ensemble"] else "—"
                     for _, k in FIG4_METRICS]
            out.append(f"| {r['algorithm']} | {r['tau_D']} | {r['lam']:g} | ensemble | "
                       + " | ".join(cells) + " | | |")
    return out


def per_seed_table(rows: list[dict]) -> list[str]:
    out = ["| algorithm | tau_D | metric | " + " | ".join(f"seed {s}" for s in rows[0]["seeds"])
           + " |", "|---|---|---|" + "---|" * len(rows[0]["seeds"])]
    for r in rows:
        for head, key in FIG4_METRICS:
            out.append(f"| {r['algorithm']} | {r['tau_D']} | {head} | "
                       + " | ".join(f"{v:.2e}" if "mse" in key else f"{v:+.4f}" for v in r[key])
                       + " |")
    return out


def calibration_lines(rows: list[dict]) -> list[str]:
    cal_rows = [r for r in rows if r.get("calibration")]
    if not cal_rows:
        return []
    levels = cal_rows[0]["calibration"]["levels"]
    K = len(cal_rows[0]["seeds"])
    out = ["", "### The ensemble's uncertainty band", "",
           "How often the exact Psi* lies inside the members' bands on the 100x100 grid: "
           f"`[min, max]` of the {K} members (nominal {1 - 2.0 ** (1 - K):.3f} = 1 - 2^(1-K) if "
           "the members' errors had median 0), and `mean ± t s/sqrt(K)` at nominal levels "
           "(exact for unbiased, independent, normal members; below nominal where they share "
           "a bias). "
           "`calibration.png` beside each checkpoint plots it.", "",
           "| algorithm | tau_D | [min, max] | " + " | ".join(f"{p:g}" for p in levels) + " |",
           "|---|---|---|" + "---|" * len(levels)]
    for r in cal_rows:
        c = r["calibration"]
        out.append(f"| {r['algorithm']} | {r['tau_D']} | {c['band_coverage']:.2f} | "
                   + " | ".join(f"{v:.2f}" for v in c["coverage"]) + " |")
    return out


def _regret_lines(tables, s) -> list[str]:
    """Where the PIRL policies' gap arises, by steps to go (``pirl_cli.truth.regret``)."""
    rows = [r for r in tables["fig4"] if r["algorithm"] == "pirl" and r["regret_by_step"]]
    if not rows:
        return []
    N = len(rows[0]["regret_by_step"][0])
    blocks = [(i, min(i + 5, N)) for i in range(0, N, 5)]  # k = 0.. : N - k steps to go
    heads = [f"n = {N - a}..{N - b + 1}" for a, b in blocks]
    out = ["", "### Where the policy loses: the gap by steps to go", "",
           "The gap splits into the expected regret of the action taken with n steps to go, "
           "along the policy's own paths, against the exact q-values (the performance-difference "
           f"identity, `pirl_cli/truth/regret.py`; {s.regret_paths} paths per start of the 100x100 "
           f"grid). Mean over seeds; n = {N} is the first step.", "",
           "| tau_D | gap (MC) | gap (regret sum) | " + " | ".join(heads) + " |",
           "|---|---|---|" + "---|" * len(blocks)]
    for r in rows:
        reg = np.asarray(r["regret_by_step"])  # [K, N]
        parts = [f"{reg[:, a:b].sum(1).mean():.4f}" for a, b in blocks]
        out.append(f"| {r['tau_D']} | {np.mean(r['gap']):.4f} | {reg.sum(1).mean():.4f} | "
                   + " | ".join(parts) + " |")
    return out


def save_h5(path: Path, tables: dict, maps: dict) -> None:
    from pirl_cli.storage import atomic_h5, stamp

    with atomic_h5(path) as f:
        stamp(f, "pirl-reproduction", json.dumps(tables["targets"]))
        for k, v in maps.items():
            f.create_dataset(f"fig1/{k}", data=np.asarray(v), track_times=False)
        for r in tables["fig4"]:
            g = f.create_group(f"fig4/{r['algorithm']}_tauD{r['tau_D']}")
            for k in ("seeds", "mse_critic_vs_mc", "mse_critic_vs_exact", "gap", "unsafe",
                      "regret_by_step"):
                if len(r[k]):
                    g.create_dataset(k, data=np.asarray(r[k]), track_times=False)
            for k, v in r["ensemble"].items():
                g.attrs[f"ensemble_{k}"] = v
        for a, row in tables["fig3"].items():
            for e, v in row.items():
                f.create_dataset(f"fig3/{a}/ep{e}", data=np.asarray(v), track_times=False)
