"""``pirl plot RUN_OR_CKPT [out=DIR]``: redraw a run's figures from its saved files, without
training or simulating anything again (issue 22 item 5).

From ``evaluation.h5`` (``pirl evaluate``), on its critic set (the system's slice or grid, its axes
named by the system's ``state_names``), for the ensemble (K > 1) or the one member:

- ``critic.png``: the critic's estimate ``max_a Q([tau, x], a)`` (TD3: ``Q(., pi)``);
- ``policy.png`` (``policy_u<i>.png`` per control input when there are several): the greedy
  action (TD3: the actor's control);
- ``policy_mc.png``: the Monte Carlo safety probability of that policy (when simulated);
- ``truth.png`` and ``error.png`` (critic minus truth, on ``[-1, 1]``): where the exact DP was
  part of the evaluation;

and from ``metrics.h5``: ``learning_curves.png``, every member's episode return (moving mean over
``window`` episodes) against episodes. Without an ``evaluation.h5`` the critic map is drawn from
the checkpoint (one forward pass on the critic set). A figure whose set cannot be drawn (more than
two varying coordinates) is skipped. Files go to ``out`` (default: the run directory), each
written atomically (:func:`pirl_cli.plots.save_figure`).
"""

from __future__ import annotations

from pathlib import Path

import h5py
import numpy as np
import torch

from pirl_cli.errors import ConfigError
from pirl_cli.storage import StorageError, read_metrics

SETTINGS = ("out", "window")


def _run_files(target: str | Path) -> tuple[Path, Path | None, Path | None]:
    """``(run dir, checkpoint or None, evaluation.h5 or None)`` of a run dir or checkpoint."""
    p = Path(target)
    if p.is_dir():
        run, ckpt = p, p / "checkpoint.h5"
    elif p.exists():
        run, ckpt = p.parent, p
    else:
        raise StorageError(f"{p}: no such run directory or checkpoint")
    ev = ckpt.with_name("evaluation.h5")
    return run, (ckpt if ckpt.exists() else None), (ev if ev.exists() else None)


def plot_run(target: str | Path, out: str | Path | None = None, window: int = 50) -> dict:
    """Draw the figures of ``target`` (a run directory or a checkpoint) into ``out``; return
    ``{"figures": [paths], "source": {...}}``. StorageError when there is nothing to draw from."""
    if int(window) < 1:
        raise ConfigError(f"window={window!r} is invalid: need a positive number of episodes")
    run, ckpt, ev = _run_files(target)
    metrics = run / "metrics.h5"
    if ckpt is None and ev is None and not metrics.exists():
        raise StorageError(f"{target}: holds no checkpoint.h5, evaluation.h5 or metrics.h5")
    out_dir = Path(out) if out is not None else run
    figures: list[str] = []
    system = None
    if ckpt is not None:
        from pirl_cli.jobs.critic import Critic

        critic = Critic.load(ckpt)
        system = critic.system
    if ev is not None:
        if system is None:
            raise StorageError(f"{ev}: its checkpoint {ckpt} is missing (the system's sets and "
                               f"names come from it)")
        figures += _evaluation_figures(ev, system, out_dir)
    elif ckpt is not None:
        es = system.eval_set(system.eval_names()[0])
        with torch.no_grad():
            v = critic.value(float(critic.cfg.tau), es.starts).double().mean(0).numpy()
        figures += _maps(out_dir, es, system, {"critic": v}, f"K = {critic.K}")
    if metrics.exists():
        figures.append(str(plot_learning_curves(out_dir / "learning_curves.png", metrics,
                                                int(window))))
    return {"run": str(run), "figures": figures,
            "source": {"checkpoint": str(ckpt) if ckpt else None,
                       "evaluation": str(ev) if ev else None,
                       "metrics": str(metrics) if metrics.exists() else None}}


def _evaluation_figures(ev: Path, system, out_dir: Path) -> list[str]:
    """The maps of one evaluation file: the ensemble's arrays, or member 0's for K = 1."""
    with h5py.File(ev, "r") as f:
        name = str(f.attrs["critic_set"])
        g = f["ensemble"] if "ensemble" in f else f
        pick = (lambda a: a[()]) if "ensemble" in f else (lambda a: a[0])
        arrays = {k: np.asarray(pick(g[k])) for k in ("critic_grid", "greedy_action_grid",
                                                      "policy_mc_grid", "exact_grid") if k in g}
        K = int(len(f["seeds"][()]))
        tau = float(f.attrs["tau"])
    try:
        es = system.eval_set(name)
    except ValueError as exc:
        raise StorageError(f"{ev}: {exc}") from None
    maps = {}
    if "critic_grid" in arrays:
        maps["critic"] = es.flat(arrays["critic_grid"])
    if "greedy_action_grid" in arrays:
        a = arrays["greedy_action_grid"]
        if a.ndim > arrays["critic_grid"].ndim:  # [m, *set layout]: one map per control input
            for i in range(a.shape[0]):
                maps[f"policy_u{i + 1}"] = es.flat(a[i])
        else:
            maps["policy"] = es.flat(a)
    if "policy_mc_grid" in arrays:
        maps["policy_mc"] = es.flat(arrays["policy_mc_grid"])
    if "exact_grid" in arrays:
        maps["truth"] = es.flat(arrays["exact_grid"])
        if "critic" in maps:
            maps["error"] = maps["critic"] - maps["truth"]
    label = "ensemble" if K > 1 else "member 0"
    return _maps(out_dir, es, system, maps, f"{label}, tau = {tau:g}")


def _maps(out_dir: Path, es, system, maps: dict[str, np.ndarray], what: str) -> list[str]:
    from pirl_cli.plots import plot_on_set

    titles = {"critic": "critic estimate", "policy": "greedy action", "policy_mc":
              "Monte Carlo safety of the policy", "truth": "exact Psi* (DP)",
              "error": "critic minus exact"}
    out = []
    for key, v in maps.items():
        if key == "error":
            scale = {"vmin": -1.0, "vmax": 1.0, "cmap": "RdBu_r", "label": "critic - exact"}
        elif key.startswith("policy_u") or key == "policy":
            lo, hi = float(np.min(v)), float(np.max(v))
            scale = {"vmin": lo, "vmax": hi if hi > lo else lo + 1.0, "cmap": "coolwarm",
                     "label": "control"}
        else:
            scale = {"label": "probability"}
        title = f"{system.name}: {titles.get(key, key)} ({what}, set {es.name})"
        path = plot_on_set(out_dir / f"{key}.png", es, v, system=system, title=title, **scale)
        if path is not None:
            out.append(str(path))
    return out


def plot_learning_curves(path: Path, metrics: Path, window: int) -> Path:
    """Every member's episode return, moving mean over ``window`` episodes."""
    from matplotlib.figure import Figure

    from pirl_cli.plots import save_figure

    tables, counts = read_metrics(metrics)
    ret = tables["return"]
    fig = Figure(figsize=(6.0, 3.8))
    ax = fig.add_subplot(1, 1, 1)
    for k in range(ret.shape[0]):
        r = ret[k, :int(counts[k])]
        if r.size == 0:
            continue
        w = min(window, r.size)
        mm = np.convolve(r, np.ones(w) / w, mode="valid")
        ax.plot(np.arange(w, r.size + 1), mm, lw=1, label=f"member {k}")
    ax.set_xlabel("episode")
    ax.set_ylabel(f"return (moving mean, {window} episodes)")
    if ret.shape[0] <= 10:
        ax.legend(fontsize=7)
    return save_figure(fig, path)


def parse_settings(args: list[str]) -> tuple[str, dict]:
    """``RUN_OR_CKPT [out=DIR] [window=N]`` -> ``(target, keyword arguments of plot_run)``."""
    targets = [a for a in args if "=" not in a]
    if len(targets) != 1:
        raise ConfigError("give one run directory or checkpoint" if not targets else
                          f"unexpected argument {targets[1]!r}; settings are key=value "
                          f"(keys: {', '.join(SETTINGS)})")
    kw: dict = {}
    for a in (a for a in args if "=" in a):
        key, val = a.split("=", 1)
        if key not in SETTINGS:
            raise ConfigError(f"unknown setting {key!r}; allowed: {', '.join(SETTINGS)}")
        if key == "window":
            try:
                kw["window"] = int(val)
            except ValueError:
                raise ConfigError(f"window={val!r} is invalid: need an integer") from None
        else:
            kw[key] = val
    return targets[0], kw


def print_plot(result: dict) -> None:
    """One line per figure written."""
    for f in result["figures"]:
        print(f"written: {f}")
