"""``pirl evaluate``: a checkpoint's critic on the paper's evaluation grid (DESIGN 4).

For every member: the critic's estimate ``max_a Q([tau, x], a)`` and the greedy-action map on
the 10x10 grid ``x1 = linspace(-1.2, 1.2, 10)``, ``x2 = linspace(-0.9, 0.9, 10)``
(``grid[i][j]`` is the value at ``(x1[j], x2[i])``). Results go to ``evaluation.h5`` beside the
checkpoint (atomically) and to a rich table or one JSON document.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from omegaconf import OmegaConf

from .config import ConfigError, whole_steps
from .critic import Critic
from .montecarlo import make_grid, to_grid
from .storage import atomic_h5, stamp

EVAL_FORMAT = "pirl-evaluation"
SETTINGS = {"tau": None}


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
    if out["tau"] is not None:
        try:
            out["tau"] = float(out["tau"])
        except (TypeError, ValueError):
            raise ConfigError(f"tau={out['tau']!r} is invalid: need a number > 0") from None
    return out


def evaluate_checkpoint(checkpoint: str | Path, tau: float | None = None) -> dict:
    """Evaluate every member of ``checkpoint``; write ``evaluation.h5``; return the results."""
    critic = Critic.load(checkpoint)
    tau = float(critic.cfg.tau) if tau is None else float(tau)
    if not tau > 0:
        raise ConfigError(f"tau={tau!r} is invalid: the outlook horizon must be > 0")
    whole_steps(tau, critic.system.dt, "tau")
    x1, x2, starts = make_grid("eval10")
    with torch.no_grad():
        q = critic.q(tau, starts)  # [K, B, A]
    value = q.max(dim=-1).values
    greedy = q.argmax(dim=-1)
    actions = critic.system.actions[:, 0].numpy()
    members = []
    for k in range(critic.K):
        grid = to_grid(value[k].double(), x1, x2)
        members.append({
            "member": k,
            "seed": critic.seeds[k],
            "episodes": int(critic.episodes[k]),
            "critic_grid": grid.tolist(),
            "critic_mean": float(grid.mean()),
            "greedy_action_grid": actions[to_grid(greedy[k], x1, x2)].tolist(),
        })
    result = {
        "checkpoint": str(checkpoint),
        "system": critic.system.name,
        "tau": tau,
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
        f.attrs["checkpoint"] = str(checkpoint)
        f.attrs["tau"] = tau
        f.create_dataset("x1", data=x1, track_times=False)
        f.create_dataset("x2", data=x2, track_times=False)
        f.create_dataset("critic_grid", data=np.stack([m["critic_grid"] for m in members]),
                         track_times=False)
        f.create_dataset("greedy_action_grid",
                         data=np.stack([m["greedy_action_grid"] for m in members]),
                         track_times=False)
        f.create_dataset("seeds", data=np.asarray(critic.seeds), track_times=False)
    result["evaluation_file"] = str(out)
    return result


def print_evaluation(result: dict) -> None:
    """A rich table per member: the critic's grid mean/min/max (MC and exact columns follow
    with the ground-truth commands)."""
    from rich.console import Console
    from rich.table import Table

    members = result.get("members") or [result]
    table = Table(title=f"pirl evaluate: {result['system']}, tau={result['tau']} "
                        f"(10x10 grid)")
    for col in ("member", "seed", "episodes", "critic mean", "critic min", "critic max"):
        table.add_column(col, justify="right")
    for m in members:
        g = np.asarray(m["critic_grid"])
        table.add_row(str(m["member"]), str(m["seed"]), str(m["episodes"]),
                      f"{g.mean():.4f}", f"{g.min():.4f}", f"{g.max():.4f}")
    console = Console()
    console.print(table)
    console.print(f"written: {result['evaluation_file']}")
