"""The cost of periodic inputs as (cos, sin) (issue 20 item 2) on dubins, in one process.

    .venv/bin/python benchmarks/bench_periodic.py [--quick] [--threads N] [--system dubins]
        [--hidden 64,64,64]

Times ``Trainer.step`` (environment step + one update, the tuned default ``algorithm=pirl``
with :mod:`bench_systems`' sizes: 64 data / 128 PDE / 64 boundary points) for K = 1 and K = 8
members, with ``network.periodic_inputs`` false (the plain inputs) and true (the encoding in the
forward, the fused jet and the TD target), *interleaved* (round-robin blocks, repeated) so that
load from other processes hits all four alike; medians over blocks (minima printed too). Before
timing it checks that both trainers take the fused path (:func:`bench_systems.check_fused_path`).
Prints ``name = value`` lines; the ratio ``periodic / plain`` per K is the cost of the encoding.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))

from bench_systems import SENT, check_fused_path, ours  # noqa: E402
from harness import out, time_contenders  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer timing blocks")
    ap.add_argument("--threads", type=int, default=1, help="torch intra-op threads")
    ap.add_argument("--system", default="dubins")
    ap.add_argument("--hidden", default="64,64,64",
                    help="hidden widths (default: the dubins experiment's 3 x 64)")
    opt = ap.parse_args()
    torch.set_num_threads(opt.threads)
    t_start = time.perf_counter()
    out("threads", torch.get_num_threads())
    out("torch", torch.__version__)
    out("system", opt.system)
    out("hidden", opt.hidden)
    reps = 5 if opt.quick else 9
    n_steps = {1: 80, 8: 40} if opt.quick else {1: 200, 8: 100}
    out("blocks", reps)
    SENT.install_reference()
    hidden = f"network.hidden=[{opt.hidden}]"
    contenders, steps, ok = {}, {}, True
    for K in (1, 8):
        for mode in ("plain", "periodic"):
            tr = ours(opt.system, K, hidden,
                      f"network.periodic_inputs={'true' if mode == 'periodic' else 'false'}")
            expect = () if mode == "plain" else tuple(1 + i for i in tr.system.periodic)
            if tr.model.periodic != expect:
                print(f"!!! {mode} K={K}: the model's periodic inputs are {tr.model.periodic}")
                ok = False
            ok = check_fused_path(opt.system, tr) and ok
            contenders[f"{mode}_K{K}"] = (lambda t=tr: t.step(10**9))
            steps[f"{mode}_K{K}"] = n_steps[K]
    t, med = time_contenders(contenders, steps, reps, SENT)
    for k in contenders:
        out(f"{k}_ms_per_step", 1e3 * med[k])
        out(f"{k}_ms_per_step_min", 1e3 * min(t[k]))
    for K in (1, 8):
        out(f"ratio_periodic_over_plain_K{K}", med[f"periodic_K{K}"] / med[f"plain_K{K}"])
        out(f"ratio_periodic_over_plain_K{K}_min",
            min(t[f"periodic_K{K}"]) / min(t[f"plain_K{K}"]))
    out("reference_calls_by_training", SENT.reference_calls())
    out("bench_total_s", time.perf_counter() - t_start)
    if not ok:
        raise SystemExit(1)


if __name__ == "__main__":
    main()
