"""What the two halves of the reproducibility fix cost (issue 19): MKL's strict CNR mode and the
aligned (padded) buffers.

    .venv/bin/python benchmarks/bench_alignment.py [--quick] [--steps N] [--blocks B]

Prints ``name = value`` lines: the median (and minimum) time of one ``Trainer.step`` (one
environment step and one DQN-PIRL update of every member) at K = 1 and K = 8, the tuned
default's sizes (64 data / 128 PDE / 64 boundary points: the workspace's greedy block has 193
rows, padded to 208), and of an evaluation forward of the ensemble on 10001 states (padded to
10016).

The two settings to compare run as separate processes (MKL reads its mode once):

    .venv/bin/python benchmarks/bench_alignment.py                       # strict, aligned
    PIRL_BLAS_STRICT=0 .venv/bin/python benchmarks/bench_alignment.py    # MKL's default mode

and the layout's cost with ``--unaligned`` (``ALIGN = 1``: no padding, the back-to-back layout
from before it). The README's "Reproducibility" section quotes the ratios of one paired run.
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
from pirl_cli.learn.dqn import DQNTrainer  # noqa: E402


def out(name: str, value) -> None:
    if isinstance(value, float):
        value = f"{value:.4g}"
    print(f"{name} = {value}", flush=True)


def _trainer(K: int) -> DQNTrainer:
    with initialize_config_module("pirl_cli.conf", version_base="1.3"):
        cfg = compose("config", overrides=[f"num_seeds={K}", "progress=false",
                                           "algorithm.learning_starts=64"])
    tr = build_trainer(cfg)
    while int(tr.replay.size.min()) < 64:  # past learning_starts: every step updates
        tr.step(10**9)
    return tr


def _blocks(fn, steps: int, blocks: int) -> list[float]:
    times = []
    for _ in range(blocks):
        t0 = time.perf_counter()
        for _ in range(steps):
            fn()
        times.append((time.perf_counter() - t0) / steps)
    return times


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--steps", type=int, default=200)
    ap.add_argument("--blocks", type=int, default=15)
    ap.add_argument("--unaligned", action="store_true",
                    help="ALIGN = 1: the back-to-back layout from before the padding (its cost)")
    args = ap.parse_args()
    if args.unaligned:
        from pirl_cli.learn import layout

        layout.ALIGN = 1
    steps, blocks = (50, 7) if args.quick else (args.steps, args.blocks)
    torch.set_num_threads(1)
    from pirl_cli import blas
    from pirl_cli.learn import layout

    out("blas_mode", blas.mode())
    out("align", layout.ALIGN)
    trainers = {K: _trainer(K) for K in (1, 8)}
    crit = trainers[8].model
    s_eval = torch.rand(8, 10001, 3, generator=torch.Generator().manual_seed(0))
    fns = {f"step_K{K}": (lambda tr=tr: tr.step(10**9)) for K, tr in trainers.items()}
    fns["eval_forward_K8_10001"] = lambda: crit(s_eval)
    res: dict[str, list[float]] = {k: [] for k in fns}
    for _ in range(blocks):  # interleaved, so that load from other processes hits all alike
        for name, fn in fns.items():
            res[name] += _blocks(fn, steps if name.startswith("step") else 5, 1)
    for name, ts in res.items():
        out(f"{name}_median_ms", 1e3 * statistics.median(ts))
        out(f"{name}_min_ms", 1e3 * min(ts))


if __name__ == "__main__":
    with torch.no_grad():
        main()
