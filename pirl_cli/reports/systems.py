"""``pirl systems``: train every shipped system with its documented default (``+experiment=NAME``,
an ensemble per system), evaluate it against the strongest ground truth it has, and write
``REPORT.md`` with one row per system and pictures (critic, truth and error on its sets).

Ground truth per system: the exact DP of the discrete chain where the state has at most 3
coordinates (every shipped system but cart-pole), the continuous-time closed form next to it
where one exists (interval, reach1d: the chain's value differs from it by the discrete-monitoring
bias, docs/design.md §9.2), and for cart-pole Monte Carlo of the learned policy against the baseline
controller's. Seeds are a held-out block (:data:`HELDOUT_SEED`): the defaults were tuned on
seeds 0-15.

Targets (issue 12): with DP ground truth, the ensemble critic's MSE against it <= 0.005 and the
ensemble policy within 0.005 of Psi*'s mean on the policy set; on cart-pole the learned policy's
Monte Carlo safety at least the baseline controller's.
"""

from __future__ import annotations

import os
import platform
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from pirl_cli.progress import Progress
from pirl_cli.reports.stats import describe, mean_std

SYSTEMS = ("interval", "reach1d", "pendulum", "dubins", "dubins_reach", "cartpole", "planar")
# issue 13's comparison of the algorithms (make controls): beard (bang-bang optimum), interval
# with control-dependent noise c = 0.5, 1, 2 (an interior optimum, ever further inside the box:
# issue 23), planar (a 2-D control) without and with control noise
CONTROLS = ("beard", "interval_noisy", "interval_noisy_c1", "interval_noisy_c2", "planar",
            "planar_noisy")
# the same with DQN's action set refined to the 11 levels per input of the DP reference (issue
# 23 item 2: the baseline a user tries first; make controls trains them by algorithm=pirl only)
CONTROLS_FINE = ("interval_noisy_fine", "interval_noisy_c1_fine", "interval_noisy_c2_fine",
                 "planar_fine", "planar_noisy_fine")
EXPERIMENTS = (*SYSTEMS, *(c for c in CONTROLS if c not in SYSTEMS), *CONTROLS_FINE)
_ORDER = {e: i for i, e in enumerate(EXPERIMENTS)}  # a merged report's row order
HELDOUT_SEED = 2000
# issue 20's targets: with a DP, the ensemble critic's MSE vs the exact solution, the ensemble
# policy's gap and the median member's gap; without one (cart-pole), the ensemble policy at least
# the baseline's and the ensemble critic's MSE against its own policy's Monte Carlo.
TARGETS = {"mse_critic_vs_exact": 0.005, "gap": 0.005, "median_member_gap": 0.01,
           "mse_critic_vs_mc": 0.005}


@dataclass
class Settings:
    out: Path
    systems: tuple[str, ...] = SYSTEMS
    seeds: int = 8
    seed: int = HELDOUT_SEED
    episodes: int | None = None  # None: each experiment's own
    paths: int = 1000
    paths_policy: int | None = None  # None: enough for a standard error <= 5e-4 on each set
    n_jobs: int = 2
    extra: tuple[str, ...] = field(default_factory=tuple)
    algorithms: tuple[str, ...] = ()  # () = each experiment's own; else a sweep over them
    control_levels: int | None = None  # the exact reference: pirl evaluate control_levels=L
    merge: bool = False  # keep the rows (and pictures) of out/REPORT.md's other systems
    progress: Any = None  # pirl_cli.progress: null (a bar on a terminal), true, false

    @classmethod
    def quick(cls, out: Path) -> Settings:
        return cls(out=out, seeds=2, episodes=200, paths=100, paths_policy=10)


def policy_paths(size: int, se: float = 5e-4) -> int:
    """Paths per state so that the mean over ``size`` states has a Monte Carlo standard error of
    at most ``se`` (``p (1 - p) <= 1/4``): at least 100, the paper's protocol."""
    return max(100, int(np.ceil(0.25 / (size * se * se))))


def _log(msg: str) -> None:
    print(f"[systems] {msg}", file=sys.stderr, flush=True)


def train_overrides(s: Settings) -> list[str]:
    """The arguments of one multirun over the systems' experiments, ``pirl train -m ...``
    (the joblib launcher, ``n_jobs`` at once)."""
    args = ["-m", f"+experiment={','.join(s.systems)}", f"num_seeds={s.seeds}",
            f"seed={s.seed}", "hydra/launcher=joblib", f"hydra.launcher.n_jobs={s.n_jobs}",
            "progress=false", f"hydra.sweep.dir={s.out / 'runs'}",
            # a run directory per row, named after it (not the job's number): a rerun of some
            # rows (merge=true) replaces exactly their runs, never another row's checkpoint
            "hydra.sweep.subdir=${hydra:runtime.choices.experiment}-"
            "${hydra:runtime.choices.algorithm}",
            "overwrite=true", *s.extra]  # a rerun replaces its own runs (issue 22 item 1)
    if s.algorithms:
        args.insert(2, f"algorithm={','.join(s.algorithms)}")
    if s.episodes is not None:
        args.append(f"episodes={s.episodes}")
    return args


def label(run: dict, s: Settings) -> tuple[str, str]:
    """``(experiment, algorithm)`` of a run of the sweep, from its saved Hydra overrides (the
    algorithm from its saved config where no override names it)."""
    import yaml

    hydra_dir = Path(run["run_dir"]) / ".hydra"
    ov = yaml.safe_load((hydra_dir / "overrides.yaml").read_text()) or []
    kv = dict(o.lstrip("+").split("=", 1) for o in ov if "=" in o)
    # the algorithm the run trained: an experiment may choose its own (planar: td3_pirl)
    cfg = yaml.safe_load((hydra_dir / "config.yaml").read_text()) or {}
    alg = kv.get("algorithm") or (cfg.get("algorithm") or {}).get("name", "pirl")
    return kv.get("experiment", run["system"]), alg


def _name(exp: str, alg: str, s: Settings) -> str:
    """A row's name: the experiment, with the algorithm whenever algorithms= was given (so that
    a rerun of one algorithm's rows, ``merge=true``, replaces exactly those rows)."""
    return f"{exp} ({alg})" if s.algorithms else exp


def reference_levels(critic, s: Settings) -> int | None:
    """The control grid of the exact reference, as
    :func:`pirl_cli.jobs.evaluate.evaluate_checkpoint` picks it."""
    from pirl_cli.jobs.evaluate import TD3_CONTROL_LEVELS

    if s.control_levels is None and critic.family == "td3":
        return TD3_CONTROL_LEVELS
    return s.control_levels


def _evaluate(ckpt: str, paths: int, paths_policy: int | None,
              control_levels: int | None = None) -> dict:
    torch.set_num_threads(1)
    from pirl_cli.jobs.critic import Critic
    from pirl_cli.jobs.evaluate import evaluate_checkpoint

    if paths_policy is None:
        system = Critic.load(ckpt).system
        paths_policy = policy_paths(system.eval_set(system.eval_names()[1]).size)
    return evaluate_checkpoint(ckpt, paths=paths, paths_policy=paths_policy,
                               control_levels=control_levels)


def run(s: Settings) -> dict:
    from joblib import Parallel, delayed

    from pirl_cli.jobs.critic import Critic
    from pirl_cli.jobs.montecarlo import exact_solution

    t0 = time.perf_counter()
    s.out.mkdir(parents=True, exist_ok=True)
    from pirl_cli.jobs.tasks import run_task

    args = train_overrides(s)
    _log("train " + " ".join(args))
    runs = run_task("train", args)  # Hydra's launcher, in this process (see run_task)
    bad = [r for r in runs if "error" in r]
    if bad:
        raise RuntimeError(f"{len(bad)} runs failed, first: {bad[0]['error']}")
    t_train = time.perf_counter() - t0
    keyed = {label(r, s): r for r in runs}
    # by experiment as listed, then by algorithm as listed (an experiment may choose its own)
    exp_at = {e: i for i, e in enumerate(s.systems)}
    alg_at = {a: i for i, a in enumerate(s.algorithms)}
    keys = sorted(keyed, key=lambda k: (exp_at.get(k[0], len(exp_at)),
                                        alg_at.get(k[1], len(alg_at)), k))
    by_name = {_name(*k, s): keyed[k] for k in keys}
    names = list(by_name)
    _log(f"trained {len(runs)} runs in {t_train:.0f} s; exact solutions and evaluations")
    # the campaign's progress (issue 22 item 2): an exact solution per run, then its evaluation
    with Progress("systems", len(runs) + len(names), setting=s.progress, unit="tasks") as bar:
        # exact solutions first, one at a time (cached), so that evaluations do not race
        for r in runs:
            c = Critic.load(r["checkpoint"])
            if c.system.state_dim <= 3:
                _log(f"exact solution for {c.system.name}")
                exact_solution(c.system, round(float(c.cfg.tau) / c.system.dt),
                               control_levels=reference_levels(c, s))
            bar.advance(info=f"exact {c.system.name}")
        t_exact = time.perf_counter() - t0 - t_train
        evals = {}
        # the costliest evaluations first, so that the last one does not run alone
        queue = sorted(names, key=lambda n: -evaluation_cost(by_name[n]["checkpoint"], s))
        jobs = Parallel(n_jobs=s.n_jobs, batch_size=1, return_as="generator")(
            delayed(_evaluate)(by_name[n]["checkpoint"], s.paths, s.paths_policy,
                               s.control_levels) for n in queue)
        for n, ev in zip(queue, jobs, strict=True):  # in order, as each finishes
            evals[n] = ev
            bar.advance(info=f"evaluated {n}")
    t_eval = time.perf_counter() - t0 - t_train - t_exact
    rows = [row(n, by_name[n], evals[n]) for n in names]
    for (exp, alg), r in zip(keys, rows, strict=True):
        r["experiment"], r["algorithm"] = exp, alg
    figs = [f for n in names for f in pictures(s.out, n, evals[n])]
    wall = time.perf_counter() - t0
    report = write_report(s, rows, figs, wall, t_train, t_eval, t_exact)
    return {"out": str(s.out), "report": str(report), "rows": rows, "wall_s": wall}


def row(name: str, run: dict, ev: dict) -> dict:
    """One line of the report: accuracy against the ground truth and the policy's gap."""
    ms = ev.get("members") or [ev]
    ens = ev.get("ensemble", {})
    ps = ev["policy_set"]["name"]
    r = {"system": name, "problem": ev["problem"], "exact": ev["exact"].startswith("dp"),
         "reference": ev["exact"],
         "members": len(ms), "seeds": [m["seed"] for m in ms], "wall_s": run["wall_s"],
         "episodes": run["episodes"], "policy_set": ps}
    for key, src in (("mse_critic_vs_exact", "mse_critic_vs_exact"),
                     ("mse_critic_vs_mc", "mse_critic_vs_mc"),
                     ("gap", f"optimality_gap_{ps}"),
                     ("policy", f"policy_mc_mean_{ps}"),
                     ("advantage", f"advantage_over_baseline_{ps}")):
        vals = [m[src] for m in ms if src in m]
        if vals:
            r[key] = vals
            if src in ens:
                r[f"ensemble_{key}"] = ens[src]
    if "baseline" in ev:
        r["baseline"] = ev["baseline"][f"policy_mc_mean_{ps}"]
    r["met"] = met(r)
    return r


def met(r: dict) -> bool | None:
    """Whether a row meets every target of :data:`TARGETS` that applies to it; the median
    member's gap is over the members' gaps, and a run of one member is its own ensemble. None
    where a figure a target needs is missing."""
    def ens(key: str) -> float | None:
        if f"ensemble_{key}" in r:
            return r[f"ensemble_{key}"]
        vals = r.get(key, [])
        return vals[0] if len(vals) == 1 else None

    if r["exact"]:
        mse, gap = ens("mse_critic_vs_exact"), ens("gap")
        if mse is None or gap is None:
            return None
        return bool(mse <= TARGETS["mse_critic_vs_exact"] and abs(gap) <= TARGETS["gap"]
                    and abs(float(np.median(r["gap"]))) <= TARGETS["median_member_gap"])
    adv, mse = ens("advantage"), ens("mse_critic_vs_mc")
    if adv is None or mse is None:
        return None
    return bool(adv >= 0 and mse <= TARGETS["mse_critic_vs_mc"])


def picture_stem(name: str) -> str:
    """The file stem of a row's picture (``beard (td3_pirl)`` ->
    ``beard_td3_pirl_critic_truth_error``); :func:`kept_from` matches pictures by it."""
    return name.replace(" (", "_").replace(")", "") + "_critic_truth_error"


def pictures(out: Path, name: str, ev: dict) -> list[str]:
    """Critic (ensemble mean), truth (exact) and their difference on the critic set."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    src = ev.get("ensemble") or ev
    crit = src["critic_grid"]
    if "axes" not in crit or "exact_grid" not in src:
        return []
    axes = crit["axes"]
    c, e = np.asarray(crit["values"]), np.asarray(src["exact_grid"]["values"])
    path = out / f"{picture_stem(name)}.png"
    if len(axes) == 1:
        fig, ax = plt.subplots(1, 2, figsize=(10, 3.6))
        ax[0].plot(axes[0], e, "k-", label="exact Psi* (DP)")
        ax[0].plot(axes[0], c, "C0--", label="critic (ensemble mean)")
        ax[0].legend(fontsize=8)
        ax[1].plot(axes[0], c - e, "C3")
        ax[1].axhline(0, color="grey", lw=0.5)
        ax[1].set_title("critic - exact")
    elif len(axes) == 2:
        fig, ax = plt.subplots(1, 3, figsize=(15, 4), constrained_layout=True)
        ext = [axes[0][0], axes[0][-1], axes[1][0], axes[1][-1]]
        for a, g, t in ((ax[0], c, "critic (ensemble mean)"), (ax[1], e, "exact Psi* (DP)")):
            im = a.imshow(g.T, origin="lower", extent=ext, vmin=0, vmax=1, aspect="auto")
            a.set_title(t)
        fig.colorbar(im, ax=ax[:2].tolist(), shrink=0.8)
        d = c - e
        lim = float(np.abs(d).max()) or 1.0
        im2 = ax[2].imshow(d.T, origin="lower", extent=ext, vmin=-lim, vmax=lim, cmap="RdBu",
                           aspect="auto")
        ax[2].set_title("critic - exact")
        fig.colorbar(im2, ax=ax[2], shrink=0.8)
    else:
        return []
    fig.suptitle(f"{name}: tau={ev['tau']}, set {ev['critic_set']['name']}")
    tmp = path.with_name(f".{path.name}.tmp.png")
    fig.savefig(tmp, dpi=100)
    plt.close(fig)
    os.replace(tmp, path)
    return [str(path)]


def _cell(r: dict, key: str, fmt: str = "{:.4g}") -> str:
    if key not in r:
        return "—"
    ens = r.get(f"ensemble_{key}")
    base = mean_std(r[key]) + f" (median {describe(r[key])['median']:.3g})"
    return base + (f"; ensemble {fmt.format(ens)}" if ens is not None else "")


def _row_order(line: str) -> tuple[int, bool, str]:
    """A merged table's order: by experiment (:data:`EXPERIMENTS`), each fine-grid row
    (``NAME_fine``) right after its experiment's rows, an experiment's algorithms by name
    (``pirl`` before ``td3_pirl``), whichever run wrote them last."""
    label = line.split("|")[1].strip()
    name, _, alg = label.partition(" (")
    base = name.removesuffix("_fine")
    return _ORDER.get(base, len(_ORDER)), name != base, alg


def kept_from(text: str, replaced: set[str]) -> tuple[dict[str, str], list[str]]:
    """The table rows (by system name) and picture lines of a previous REPORT.md whose system is
    not in ``replaced`` (``merge=true``)."""
    rows: dict[str, str] = {}
    pics: list[str] = []
    in_table = False
    for line in text.splitlines():
        if line.startswith("|---"):
            in_table = True
            continue
        if in_table and line.startswith("| "):
            name = line.split("|")[1].strip()
            if name not in replaced:
                rows[name] = line
        elif in_table and not line.startswith("|"):
            in_table = False
        if line.startswith("!["):
            if line[2:line.index("]")] not in {picture_stem(n) for n in replaced}:
                pics.append(line)
    return rows, pics


def evaluation_cost(ckpt: str, s: Settings) -> float:
    """A run's evaluation cost in network multiply-adds if every path lived to the horizon
    (:func:`_evaluate`'s sets and paths; the ensemble's policy costs K forwards per path and
    step, a TD3 ensemble's K^2 twin-critic forwards): what orders the evaluations."""
    from pirl_cli.jobs.critic import Critic

    c = Critic.load(ckpt)
    cs, ps = (c.system.eval_set(n) for n in c.system.eval_names()[:2])
    paths_policy = s.paths_policy or policy_paths(ps.size)
    hidden = [int(h) for h in c.cfg.network.hidden]
    macs = sum(a * b for a, b in zip(hidden[:-1], hidden[1:], strict=True)) + 8 * hidden[0]
    per_step = 2 * c.K + (2 * c.K * c.K if c.family == "td3" else 0)  # members + ensemble
    n_steps = round(float(c.cfg.tau) / c.system.dt)
    return float(cs.size * s.paths + ps.size * paths_policy) * n_steps * per_step * macs


def _own_algorithms(rows: list[dict], s: Settings) -> str:
    """The report's note on experiments whose documented default is not DQN-PIRL (planar:
    TD3-PIRL), where no ``algorithms=`` names the algorithm in each row."""
    own = [f"{r['system']}: `algorithm={r['algorithm']}`" for r in rows
           if not s.algorithms and r.get("algorithm", "pirl") != "pirl"]
    return f" (DQN-PIRL, `algorithm=pirl`, except {', '.join(own)})" if own else ""


def write_report(s: Settings, rows: list[dict], figs: list[str], wall, t_train, t_eval,
                 t_exact: float = 0.0) -> Path:
    lines = ["# pirl: the systems library against its ground truth", "",
             f"Wall time: **{wall / 60:.1f} min** (training {t_train / 60:.1f} min, exact "
             f"solutions {t_exact / 60:.1f} min (cached after their first solve), evaluation "
             f"{t_eval / 60:.1f} min: {100 * t_eval / wall:.0f}% of the wall time) on "
             f"{platform.machine()} with {os.cpu_count()} cores, "
             f"torch {torch.__version__}. Each system: `pirl train +experiment=NAME` (its "
             f"documented default) with {s.seeds} seeds from {s.seed}"
             + (" (held out: whatever tuning the defaults had used seeds 0-15)"
                if s.seed >= 16 else "")
             + _own_algorithms(rows, s)
             + f", `pirl evaluate` with {s.paths} Monte Carlo paths per state of the critic set "
             f"and, on the policy set, "
             + (f"{s.paths_policy}" if s.paths_policy else "enough for a standard error of "
                "at most 5e-4 of its mean (at least 100)")
             + ". Over seeds: mean "
             "± std (ddof = 1), the median, and the ensemble (the members' mean critic; the "
             "greedy policy of their mean Q).", "",
             "Targets (issue 20): with DP ground truth, the ensemble critic's MSE vs the exact "
             f"solution <= {TARGETS['mse_critic_vs_exact']}, the ensemble policy within "
             f"{TARGETS['gap']} of Psi*'s mean on the policy set and the median member's within "
             f"{TARGETS['median_member_gap']}; on cart-pole (no DP) the learned ensemble policy's "
             "Monte Carlo safety at least the baseline controller's and the ensemble critic's MSE "
             f"against its own policy's Monte Carlo <= {TARGETS['mse_critic_vs_mc']} (critic "
             "set, C minus T).", "",
             *(["Algorithms: " + ", ".join(f"`algorithm={a}`" for a in s.algorithms)
                + " on each experiment, the same budget (episodes, seeds). Exact reference: "
                + (f"the DP over {s.control_levels} control levels per input over the control "
                   "box for every run (`pirl evaluate control_levels=...`), so a finite action "
                   "set's loss to the continuous optimum counts in its gap."
                   if s.control_levels else "each run's own (a DQN's actions, a TD3's box)."),
                ""] if s.algorithms else []),
             "| system | problem | truth | MSE critic vs truth | policy gap to Psi* (policy "
             "set) | policy vs baseline | episodes | wall s | target met |",
             "|---|---|---|---|---|---|---|---|---|"]
    verdict = {True: "yes", False: "NO"}
    for r in rows:
        truth = r["reference"].replace("dp", "exact DP", 1) if r["exact"] else \
            "Monte Carlo, baseline"
        adv = _cell(r, "advantage")
        if "baseline" in r:
            adv += f" (baseline {r['baseline']:.4f})"
        lines.append(f"| {r['system']} | {r['problem']} | {truth} | "
                     f"{_cell(r, 'mse_critic_vs_exact')} | {_cell(r, 'gap')} | {adv} | "
                     f"{r['episodes']} | {r['wall_s']:.0f} | {verdict.get(r.get('met'), '—')} |")
    path = s.out / "REPORT.md"
    pics = [f"![{Path(f).stem}]({Path(f).name})" for f in figs]
    if s.merge and path.exists():
        kept_rows, kept_pics = kept_from(path.read_text(), {r["system"] for r in rows})
        if kept_rows:
            i = lines.index("|---|---|---|---|---|---|---|---|---|")
            lines[i - 1:i - 1] = [
                "Merged: the rows of " + ", ".join(r["system"] for r in rows) + " are from this "
                "run; the rows of " + ", ".join(kept_rows) + " are kept from the previous "
                "report in this folder (its own run: see its history in git).", ""]
            n_new = len(rows)
            table = lines[-n_new:] + list(kept_rows.values())
            table.sort(key=_row_order)
            lines[-n_new:] = table
            pics += kept_pics
    if (s.out / "ABLATION.md").exists():  # the hand-kept ablations of the learning levers
        lines += ["", "The learning levers (issue 20), each against the default on tuning seeds "
                  "(0-15), are in [ABLATION.md](ABLATION.md)."]
    lines += ["", "## Pictures", ""] + pics
    tmp = s.out / ".REPORT.md.tmp"
    tmp.write_text("\n".join(lines) + "\n")
    os.replace(tmp, path)
    return path
