"""``pirl compare``: runs and sweeps side by side, mean +- std over seeds.

Reads run directories read-only (a run is a directory holding ``metrics.h5``; a sweep directory
holds several), groups runs by the config keys whose values differ between them (``algorithm``,
``lam``, ``tau_D``, ...; seeds and bookkeeping keys excluded), treats every ensemble member as
one seed, and reports per group: learning curves (moving mean of the episode return, window
500 by default, with std bands), unsafe training episodes, and every evaluation metric found in
``evaluation.h5`` beside the runs' checkpoints, as mean ± std (ddof = 1,
:mod:`pirl_cli.reports.stats`)
and median over seeds. Where a run was evaluated as an ensemble (K > 1), the group also gets an
``ensemble`` row: the ensemble estimator's metrics (one value per run; mean ± std over the
group's runs). Writes ``comparison.h5``, ``comparison.md`` and PNG figures into the output
directory.
"""

from __future__ import annotations

import datetime as _dt
import sys
from pathlib import Path

import numpy as np
from omegaconf import OmegaConf

from pirl_cli.errors import ConfigError
from pirl_cli.progress import Progress
from pirl_cli.reports.stats import describe
from pirl_cli.storage import (
    READABLE_VERSIONS,
    StorageError,
    atomic_h5,
    atomic_write_bytes,
    open_pirl_file,
    read_config,
    read_metrics,
    stamp,
)

COMPARE_FORMAT = "pirl-comparison"
IGNORED_KEYS = {"seed", "resume", "progress", "threads", "device", "checkpoint_every",
                "episodes", "num_seeds", "overwrite", "logger"}


def find_runs(paths: list[str]) -> list[Path]:
    """Every directory under ``paths`` (or equal to one) that holds a ``metrics.h5``."""
    runs: list[Path] = []
    for p in map(Path, paths):
        if p.is_file() and p.suffix == ".h5":
            p = p.parent
        if not p.exists():
            raise StorageError(f"{p}: no such run or sweep directory")
        found = sorted({m.parent for m in p.rglob("metrics.h5")})
        if not found:
            raise StorageError(f"{p}: holds no run (no metrics.h5 below it)")
        runs += [r for r in found if r not in runs]
    return runs


def _flatten(d: dict, prefix: str = "") -> dict:
    out = {}
    for k, v in d.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict):
            out.update(_flatten(v, f"{key}."))
        else:
            out[key] = v if not isinstance(v, list) else tuple(v)
    return out


def moving_mean(x: np.ndarray, window: int) -> np.ndarray:
    """Trailing moving mean along the last axis (window shortened at the start)."""
    c = np.cumsum(np.concatenate([np.zeros(x.shape[:-1] + (1,)), x], axis=-1), axis=-1)
    n = np.arange(1, x.shape[-1] + 1)
    lo = np.maximum(0, n - window)
    return (c[..., n] - c[..., lo]) / (n - lo)


def load_run(run: Path) -> dict:
    """The config, per-member metrics tables and evaluation metrics of one run."""
    with open_pirl_file(run / "metrics.h5", "pirl-metrics", READABLE_VERSIONS) as f:
        cfg = OmegaConf.to_container(read_config(f), resolve=True)
        seeds = [int(s) for s in np.asarray(f.attrs["seeds"]).ravel()]
    table, counts = read_metrics(run / "metrics.h5")
    evals: dict[str, np.ndarray] = {}
    ensemble: dict[str, float] = {}
    ev = run / "evaluation.h5"
    stale = None
    if ev.exists():
        with open_pirl_file(ev, "pirl-evaluation", READABLE_VERSIONS) as f:
            stale = stale_reason(run, f.attrs.get("checkpoint_sha256"))
            if stale is None:  # a stale evaluation is another checkpoint's: left out
                if "summary" in f:
                    evals = {k: np.asarray(f["summary"][k][()], dtype=float)
                             for k in f["summary"]}
                if "ensemble/summary" in f:
                    g = f["ensemble/summary"]
                    ensemble = {k: float(g[k][()]) for k in g}
    return {"run": run, "config": cfg, "table": table, "counts": counts, "seeds": seeds,
            "eval": evals, "ensemble": ensemble, "stale": stale}


def stale_reason(run: Path, recorded) -> str | None:
    """Why a run's ``evaluation.h5`` is not of its current ``checkpoint.h5`` (None: it is).
    ``pirl evaluate`` records the sha256 of the checkpoint's bytes as the root attribute
    ``checkpoint_sha256`` (issue 22 item 1); an evaluation without it cannot be vouched for."""
    from pirl_cli.jobs.rundir import file_sha256

    if recorded is None:
        return "it records no checkpoint_sha256 (written before pirl evaluate recorded it)"
    if isinstance(recorded, bytes):
        recorded = recorded.decode()
    ckpt = run / "checkpoint.h5"
    if not ckpt.exists():
        return "its run has no checkpoint.h5"
    if file_sha256(ckpt) != str(recorded):
        return "it was computed from another checkpoint.h5 (the run was retrained)"
    return None


def group_runs(runs: list[dict]) -> tuple[list[str], dict[tuple, list[dict]]]:
    """``(keys, groups)``: the differing config keys and the runs per combination of values."""
    flats = [_flatten(r["config"]) for r in runs]
    all_keys = sorted(set().union(*flats))
    keys = [k for k in all_keys
            if k.split(".")[0] not in IGNORED_KEYS
            and len({repr(f.get(k)) for f in flats}) > 1]
    # a group choice (algorithm=dqn) changes many keys; name the group by its `name` if present
    named = {k.split(".")[0] for k in keys if k.endswith(".name")}
    keys = [k for k in keys if k.split(".")[0] not in named or k.endswith(".name")]
    groups: dict[tuple, list[dict]] = {}
    for r, f in zip(runs, flats, strict=True):
        groups.setdefault(tuple(f.get(k) for k in keys), []).append(r)
    return keys, groups


def summarise(group: list[dict], window: int) -> dict:
    """Statistics over every member (seed) of a group, and over its runs' ensembles."""
    curves, unsafe, ret_final, evals, ens = [], [], [], {}, {}
    for r in group:
        t, counts = r["table"], r["counts"]
        E = int(counts.min())  # the curves of a run in progress: the episodes all members did
        curves.append(moving_mean(t["return"][:, :E], window))
        for k, c in enumerate(counts):
            unsafe.append(float(c - np.sum(t["safe"][k, :c])))
            ret_final.append(float(np.mean(t["return"][k, max(0, c - 100):c])) if c else np.nan)
        for k, v in r["eval"].items():
            evals.setdefault(k, []).append(np.atleast_1d(v))
        for k, v in r["ensemble"].items():
            ens.setdefault(k, []).append(v)
    E = min(c.shape[1] for c in curves)
    curve = np.concatenate([c[:, :E] for c in curves])
    stats = {"seeds": int(curve.shape[0]), "episodes": E,
             "stale": sum(1 for r in group if r.get("stale"))}
    for name, vals in [("unsafe_episodes", unsafe), ("final_return_last100", ret_final),
                       *sorted((k, np.concatenate(v)) for k, v in evals.items())]:
        stats[name] = describe(vals)
    if ens:
        stats["ensemble"] = {k: describe(v) for k, v in sorted(ens.items())}
    sd = curve.std(0, ddof=1) if curve.shape[0] > 1 else np.zeros(curve.shape[1])
    return {"stats": stats, "curve_mean": curve.mean(0), "curve_std": sd}


def label(keys: list[str], values: tuple) -> str:
    return ", ".join(f"{k.removesuffix('.name')}={v}" for k, v in zip(keys, values, strict=True)
                     ) or "all runs"


def compare(paths: list[str], out: str | None = None, window: int = 500,
            progress=None) -> dict:
    """Compare the runs under ``paths`` (see the module docstring); ``progress`` as in
    :mod:`pirl_cli.progress` (loading the runs)."""
    if window < 1:
        raise ConfigError(f"window={window} is invalid: need a positive integer")
    found = find_runs(paths)
    runs = []
    with Progress("compare", len(found), setting=progress, unit="runs") as bar:
        for r in found:
            runs.append(load_run(r))
            bar.advance()
    for r in runs:
        if r["stale"]:
            print(f"pirl compare: {r['run']}/evaluation.h5 left out: {r['stale']}; rerun "
                  f"pirl evaluate {r['run']}/checkpoint.h5", file=sys.stderr)
    keys, groups = group_runs(runs)
    out_dir = Path(out) if out else Path("outputs") / "compare" / _dt.datetime.now().strftime(
        "%Y-%m-%d/%H-%M-%S")
    summaries = {label(keys, vals): summarise(g, window) for vals, g in groups.items()}
    result = {
        "out_dir": str(out_dir),
        "group_keys": keys,
        "groups": [{"label": lab, "runs": [str(r["run"]) for r in g], **summaries[lab]["stats"]}
                   for lab, g in zip(summaries, groups.values(), strict=True)],
        "window": window,
    }
    out_dir.mkdir(parents=True, exist_ok=True)
    with atomic_h5(out_dir / "comparison.h5") as f:
        stamp(f, COMPARE_FORMAT, OmegaConf.to_yaml({"paths": paths, "window": window}))
        for i, (lab, s) in enumerate(summaries.items()):
            g = f.create_group(f"group{i}")
            g.attrs["label"] = lab
            g.create_dataset("curve_mean", data=s["curve_mean"], track_times=False)
            g.create_dataset("curve_std", data=s["curve_std"], track_times=False)
            for name, st in s["stats"].items():
                if name == "ensemble":
                    for key, est in st.items():
                        g.attrs[f"ensemble_{key}_mean"] = est["mean"]
                        g.attrs[f"ensemble_{key}_std"] = est["std"]
                elif isinstance(st, dict):
                    for stat in ("mean", "std", "median"):
                        g.attrs[f"{name}_{stat}"] = st[stat]
    atomic_write_bytes(out_dir / "comparison.md", markdown_table(result).encode())
    _plot_curves(out_dir / "learning_curves.png", summaries, window)
    result["files"] = [str(out_dir / n) for n in
                       ("comparison.h5", "comparison.md", "learning_curves.png")]
    return result


def metric_names(result: dict) -> list[str]:
    names: list[str] = []
    for g in result["groups"]:
        for k, v in g.items():
            if isinstance(v, dict) and k != "ensemble" and k not in names:
                names.append(k)
    return names


def _cell(st: dict | None) -> str:
    if st is None:
        return "—"
    if st["n"] == 1:
        return f"{st['mean']:.4g}"
    return f"{st['mean']:.4g} ± {st['std']:.2g} (median {st['median']:.4g})"


def rows(result: dict) -> list[tuple[str, str, list[str]]]:
    """``(label, seeds, cells)`` per group, then a row for its ensembles where it has some."""
    names = metric_names(result)
    out = []
    for g in result["groups"]:
        out.append((g["label"], str(g["seeds"]),
                    [str(g.get("stale", 0)), *(_cell(g.get(n)) for n in names)]))
        if "ensemble" in g:
            e = g["ensemble"]
            out.append((f"{g['label']} [ensemble]", f"{len(g['runs'])} run(s)",
                        [str(g.get("stale", 0)), *(_cell(e.get(n)) for n in names)]))
    return out


def markdown_table(result: dict) -> str:
    names = ["stale", *metric_names(result)]
    lines = ["| group | seeds | " + " | ".join(names) + " |",
             "|---|---|" + "---|" * len(names)]
    for lab, seeds, cells in rows(result):
        lines.append(f"| {lab} | {seeds} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def _plot_curves(path: Path, summaries: dict, window: int) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4))
    for lab, s in summaries.items():
        m, sd = s["curve_mean"], s["curve_std"]
        ep = np.arange(1, m.size + 1)
        ax.plot(ep, m, label=lab)
        ax.fill_between(ep, m - sd, m + sd, alpha=0.2)
    ax.set_xlabel("episode")
    ax.set_ylabel(f"return (moving mean, window {window})")
    ax.set_ylim(-0.05, 1.05)
    ax.legend(fontsize=8)
    fig.tight_layout()
    tmp = path.with_name(f".{path.name}.tmp.png")
    fig.savefig(tmp, dpi=120)
    plt.close(fig)
    tmp.replace(path)


def print_comparison(result: dict, width: int | None = None) -> None:
    """The comparison on stdout, legible at 80 columns: one column per group and one row per
    metric (the stale count first) where the groups fit the width, else one block per group."""
    from rich.console import Console
    from rich.table import Table

    console = Console(width=width) if width else Console()
    names = ["stale", *metric_names(result)]
    body = rows(result)
    title = (f"pirl compare ({len(result['groups'])} groups; by "
             f"{', '.join(result['group_keys']) or 'nothing'})")
    name_w = max(len(n) for n in names)
    cell_w = max([len(c) for _, _, cells in body for c in cells] + [len(lab) for lab, _, _ in body])
    if name_w + 3 + len(body) * (cell_w + 3) <= console.width:
        table = Table(title=title)
        table.add_column("metric")
        for lab, _, _ in body:
            table.add_column(lab, justify="right")
        table.add_row("seeds", *(seeds for _, seeds, _ in body))
        for i, n in enumerate(names):
            table.add_row(n, *(cells[i] for _, _, cells in body))
        console.print(table)
    else:
        console.print(title)
        for lab, seeds, cells in body:
            table = Table(title=f"{lab} (seeds: {seeds})", show_header=False)
            table.add_column("metric")
            table.add_column("value", justify="right")
            for n, c in zip(names, cells, strict=True):
                table.add_row(n, c)
            console.print(table)
    for p in result["files"]:
        console.print(f"written: {p}", soft_wrap=True)
