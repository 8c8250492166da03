"""Cost of the physics term per training step (issue 20 item 1): pde vs bellman vs both.

    .venv/bin/python benchmarks/bench_bellman.py [--system beard] [--K 4] [--reps 7] [--steps 20]
        [--extra KEY=VALUE ...]

Times ``DQNTrainer.step`` (one environment step and one update of K members) of the tuned
default (``algorithm=pirl``) on a system, for the physics term off (``lam=0``), ``pde``,
``bellman`` with each quadrature rule (``J`` nodes per point and action: ``bellman_nodes``
across dC's nearest face times the rule's nodes along it), and ``both``; interleaved
round-robin blocks (as benchmarks/bench_update.py does, so that load from other processes hits
all alike), the median and minimum over blocks. Prints ``name = value`` lines; ratios against
``pde`` use medians.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import torch
from hydra import compose, initialize_config_module

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from pirl_cli.jobs.train import build_trainer  # noqa: E402


def trainer(system: str, K: int, extra: list[str], *overrides: str):
    with initialize_config_module("pirl_cli.conf", version_base="1.3"):
        cfg = compose("config", overrides=[f"system={system}", f"num_seeds={K}", *extra,
                                           *overrides])
    tr = build_trainer(cfg)
    for _ in range(int(cfg.algorithm.learning_starts) + 5):  # every later step updates
        tr.step(10**9)
    return tr


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--system", default="beard")
    ap.add_argument("--K", type=int, default=4)
    ap.add_argument("--reps", type=int, default=7)
    ap.add_argument("--steps", type=int, default=20)
    ap.add_argument("--extra", nargs="*", default=[], help="overrides for every contender")
    args = ap.parse_args()
    torch.set_num_threads(1)
    variants = {
        "no_physics": ["lam=0"],
        "pde": [],
        "bellman_gh3": ["algorithm.physics=bellman", "algorithm.bellman_nodes=3"],
        "bellman_gh5": ["algorithm.physics=bellman"],
        "bellman_cub3_q3": ["algorithm.physics=bellman", "algorithm.bellman_rule=cubature3",
                            "algorithm.bellman_nodes=3"],
        "bellman_cub3_q5": ["algorithm.physics=bellman", "algorithm.bellman_rule=cubature3"],
        "bellman_cub5_q5": ["algorithm.physics=bellman", "algorithm.bellman_rule=cubature5"],
        "both_cub3_q5": ["algorithm.physics=both", "algorithm.bellman_rule=cubature3"],
    }
    trainers = {k: trainer(args.system, args.K, args.extra, *v) for k, v in variants.items()}
    times: dict[str, list[float]] = {k: [] for k in trainers}
    for _ in range(args.reps):
        for name, tr in trainers.items():
            t0 = time.perf_counter()
            for _ in range(args.steps):
                tr.step(10**9)
            times[name].append((time.perf_counter() - t0) / args.steps)
    print(f"system = {args.system}\nK = {args.K}\nextra = {' '.join(args.extra) or '-'}")
    for name, tr in trainers.items():
        rule = getattr(tr, "bellman_rule", None)
        nodes = rule.size * tr.settings.bellman_nodes if rule is not None else "-"
        print(f"{name}_nodes = {nodes}")
    med = {k: statistics.median(v) for k, v in times.items()}
    for name, v in times.items():
        print(f"{name}_ms_median = {1e3 * med[name]:.3f}")
        print(f"{name}_ms_min = {1e3 * min(v):.3f}")
        print(f"{name}_vs_pde = {med[name] / med['pde']:.3f}")


if __name__ == "__main__":
    main()
