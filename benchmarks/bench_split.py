"""What splitting an ensemble over the cores buys (issue 20 item 4, `pirl merge`): one training
step of K members in one process against one of K / J members, J processes side by side.

    .venv/bin/python benchmarks/bench_split.py [--experiment cartpole] [--K 8] [--J 2]
        [--reps 5] [--steps 40] [--extra KEY=VALUE ...]

Times ``Trainer.step`` (one environment step and one update of every member, after
``learning_starts``) of ``+experiment=NAME`` at ``num_seeds=K`` and at ``num_seeds=K/J``,
interleaved round-robin blocks in one process on one thread (``harness.interleaved``: load
from other processes hits both alike); medians and minimums over the blocks. Prints ``name =
value`` lines; ``split_speedup`` = ``t(K) / t(K / J)``: the wall-time ratio of one K-member run
on one core against J runs of K / J members on J cores (each its own core; the members are
the same runs either way, and ``pirl merge`` joins them back into the K-member checkpoint).
Where the step is bound by the members' arithmetic, not by the loop's per-step overhead, the
ratio tends to J.
"""

from __future__ import annotations

import argparse
import statistics

import torch
from harness import compose_cfg, interleaved, out, warmed_trainer

from pirl_cli.config import register_schema


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--experiment", default="cartpole", help="conf/experiment/NAME.yaml")
    ap.add_argument("--K", type=int, default=8, help="members of the whole run")
    ap.add_argument("--J", type=int, default=2, help="processes it is split into")
    ap.add_argument("--reps", type=int, default=5, help="round-robin blocks")
    ap.add_argument("--steps", type=int, default=40, help="steps per block")
    ap.add_argument("--extra", nargs="*", default=[], help="further overrides (KEY=VALUE)")
    args = ap.parse_args()
    if args.K % args.J:
        raise SystemExit(f"--K {args.K} is not a multiple of --J {args.J}")
    torch.set_num_threads(1)
    register_schema()  # conf/config.yaml names the schema (as pirl_cli.jobs.tasks does)
    sizes = {"whole": args.K, "part": args.K // args.J}
    trainers = {name: warmed_trainer(compose_cfg(f"+experiment={args.experiment}",
                                                 f"num_seeds={k}", "threads=1", *args.extra))
                for name, k in sizes.items()}
    contenders = {name: (lambda tr=tr: tr.step(10**9)) for name, tr in trainers.items()}
    for fn in contenders.values():  # warm-up
        for _ in range(5):
            fn()
    t = interleaved(contenders, dict.fromkeys(contenders, args.steps), args.reps)
    out("experiment", args.experiment)
    out("extra", " ".join(args.extra) or "-")
    out("torch", torch.__version__)
    med = {k: statistics.median(v) for k, v in t.items()}
    for name, k in sizes.items():
        out(f"K{k}_ms_per_step", 1e3 * med[name])
        out(f"K{k}_ms_per_step_min", 1e3 * min(t[name]))
    speedup = med["whole"] / med["part"]
    out("split_speedup", speedup)


if __name__ == "__main__":
    main()
