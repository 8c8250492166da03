"""Benchmark of ``pirl evaluate`` (issue 22 item 3): the wall and CPU time of evaluating a K = 8
checkpoint of every shipped system with its default settings and the DP cached.

    .venv/bin/python benchmarks/bench_evaluate.py [--systems a,b] [--dir DIR] [--episodes 30]
        [--label NAME] [--out FILE.jsonl] [--threads N] [key=value ...]

For every system (default: all of ``pirl_cli.reports.systems.EXPERIMENTS``) it trains, if
``DIR/<system>/checkpoint.h5`` is missing, ``pirl train +experiment=<system> episodes=E
num_seeds=8 threads=1`` into ``DIR/<system>`` (a small budget: the evaluation's cost depends on
the members' weights only through how long their paths survive, so a ratio between two checkouts
holds, but the absolute time of a trained checkpoint whose paths survive longer is higher:
cart-pole 41-45 CPU s at 30 episodes, 126-153 at 5000; give ``--dir`` trained runs), then evaluates
it once with one path per start (to put the exact DP into the cache, untimed), then once with
the evaluation's defaults (or the given ``key=value`` settings), timed: wall seconds and the
process's CPU seconds (user + system, all threads), so that a run on a loaded machine still
says how much work it took. One JSON line per system goes to ``--out`` (appended) and a
Markdown table to stdout.

To time another checkout (the code before a change), put it first on the path:
``PYTHONPATH=/path/to/checkout .venv/bin/python benchmarks/bench_evaluate.py --label before``.
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import time
from pathlib import Path


def cpu_seconds() -> float:
    """This process's user + system CPU time (every thread)."""
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def ensure_checkpoint(system: str, run: Path, episodes: int) -> Path:
    """``run/checkpoint.h5``, trained with a small budget if it is missing."""
    ckpt = run / "checkpoint.h5"
    if not ckpt.exists():
        subprocess.run([sys.executable, "-m", "pirl_cli", "train", f"+experiment={system}",
                        f"episodes={episodes}", "num_seeds=8", "threads=1", "progress=false",
                        f"hydra.run.dir={run}"], check=True, capture_output=True)
    return ckpt


def main() -> int:
    import pirl_cli
    from pirl_cli.jobs.evaluate import evaluate_checkpoint
    from pirl_cli.jobs.evaluation_settings import parse_settings
    from pirl_cli.reports.systems import EXPERIMENTS

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--systems", default=",".join(EXPERIMENTS))
    ap.add_argument("--dir", default="/tmp/pirl-bench-evaluate")
    ap.add_argument("--episodes", type=int, default=30)
    ap.add_argument("--label", default="this checkout")
    ap.add_argument("--out", default=None)
    ap.add_argument("--threads", type=int, default=None,
                    help="torch threads (1: CPU seconds are work, not other threads' spinning)")
    ap.add_argument("settings", nargs="*")
    args = ap.parse_args()
    settings = parse_settings(args.settings)
    if args.threads is not None:
        import torch

        torch.set_num_threads(args.threads)
    rows = []
    for system in [s for s in args.systems.split(",") if s]:
        ckpt = ensure_checkpoint(system, Path(args.dir) / system, args.episodes)
        evaluate_checkpoint(ckpt, **{**settings, "paths": 1, "paths_policy": 1})  # DP cached
        c0, t0 = cpu_seconds(), time.perf_counter()
        res = evaluate_checkpoint(ckpt, **settings)
        wall, cpu = time.perf_counter() - t0, cpu_seconds() - c0
        ens = res.get("ensemble", res)
        ps = res["policy_set"]["name"]
        row = {"label": args.label, "system": system, "wall_s": round(wall, 2),
               "cpu_s": round(cpu, 2), "members": len(res.get("members", [res])),
               "pirl": str(Path(pirl_cli.__file__).parent),
               "ensemble_policy": ens.get(f"policy_mc_mean_{ps}"),
               "ensemble_policy_se": ens.get(f"policy_mc_mean_{ps}_se"),
               "ensemble_mse_critic_vs_mc": ens.get("mse_critic_vs_mc")}
        rows.append(row)
        print(json.dumps(row), flush=True)
        if args.out:
            with open(args.out, "a") as f:
                f.write(json.dumps(row) + "\n")
    print(f"\n| system | wall s | CPU s | ({args.label}) |\n|---|---|---|---|")
    for r in rows:
        print(f"| {r['system']} | {r['wall_s']:.1f} | {r['cpu_s']:.1f} | |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
