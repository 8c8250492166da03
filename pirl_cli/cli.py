"""The ``pirl`` command line: a thin Typer layer that wires configs to the library.

Commands that produce runs (``train``, ``montecarlo``, ``solve``) forward their arguments to a
real ``@hydra.main`` task (see :mod:`pirl_cli.jobs.tasks`), so Hydra's multirun (``-m``), launchers
(``hydra/launcher=joblib``), ``--cfg job``, ``hydra.run.dir=...`` and its output layout all work.
Before launching, the overrides are composed once with Hydra's compose API and validated, so a
typo fails at once with a one-line message and exit code 2, before any run directory exists.
Read-only commands (``evaluate``, ``compare``) take a path and ``key=value`` settings.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import typer

from pirl_cli.errors import UserError, fail

app = typer.Typer(
    add_completion=False,
    no_args_is_help=True,
    help=(
        "pirl: physics-informed RL estimates of the maximal safety probability of stochastic "
        "control systems (Hoshino & Nakahira, ACC 2024).\n\n"
        "Examples:\n\n"
        "  pirl train system=beard tau_D=1.0 seed=3\n\n"
        "  pirl train -m seed=0,1,2 hydra/launcher=joblib\n\n"
        "  pirl evaluate outputs/DATE/TIME/checkpoint.h5 --json"
    ),
    pretty_exceptions_enable=False,
    # help as written: rich markup would eat "[tau, x]" and "[key=value ...]" (issue 22 item 8)
    rich_markup_mode=None,
)

FORWARD = {"allow_extra_args": True, "ignore_unknown_options": True,
           "help_option_names": ["--help"]}


def _emit_json(doc: object) -> None:
    sys.stdout.write(json.dumps(doc, indent=2, default=_json_default) + "\n")
    sys.stdout.flush()


def _report(command: str, as_json: bool, run, show) -> None:
    """``result = run()`` (a user error: one line, exit 2), then one JSON document with
    ``--json``, else ``show(result)``."""
    try:
        result = run()
    except UserError as exc:
        fail(f"pirl {command}: {exc}")
    if as_json:
        _emit_json(result)
    else:
        show(result)


def _json_default(o: object):
    import numpy as np

    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, np.generic):
        return o.item()
    return str(o)


def _forward(task_name: str, args: list[str], as_json: bool) -> None:
    """Run the Hydra task ``task_name`` with ``args`` (:func:`pirl_cli.jobs.tasks.run_task`) and
    report its jobs' results: one JSON document with ``--json``, errors on stderr."""
    from pirl_cli.jobs import tasks

    try:
        docs = tasks.run_task(task_name, args)
    except UserError as exc:
        fail(f"pirl {task_name}: {exc}")
    errors = [d for d in docs if "error" in d]
    if as_json and docs:
        multi = any(a in ("-m", "--multirun") for a in args)
        _emit_json({"runs": docs} if multi or len(docs) > 1 else docs[0])
    elif task_name in ("solve", "montecarlo"):  # the result and where it is, without --json
        import importlib

        table = importlib.import_module(f"pirl_cli.jobs.{task_name}").result_table
        for d in docs:
            if "error" not in d:
                print(table(d))
    if errors:
        if not as_json:
            for d in errors:
                print(f"pirl {task_name}: error: {d['error']}", file=sys.stderr)
        raise typer.Exit(2)


@app.command(context_settings=FORWARD)
def train(
    ctx: typer.Context,
    as_json: bool = typer.Option(False, "--json", help="print one JSON document on stdout"),
) -> None:
    """Train PIRL / DQN critics: `pirl train [OVERRIDES] [-m] [--json]`.

    OVERRIDES are Hydra overrides of conf/config.yaml, e.g. system=beard tau_D=1.0 lam=5e-3
    seed=3 episodes=500 num_seeds=8 algorithm=dqn hydra.run.dir=DIR. `-m` sweeps
    (seed=0,1,2), `--cfg job` prints the composed config (every algorithm.* and network.* key).
    Writes checkpoint.h5, metrics.h5 and train.log in the run directory (outputs/DATE/TIME).

    \b
    Settings (key=value):
      system=NAME          conf/system/*.yaml (beard, dubins, ...) or your own
      network=mlp          network.hidden=[32,32,32] network.activation=tanh
      algorithm=NAME       pirl, pirl_paper, pirl_boundary, dqn, reward_shaping,
                           td3_pirl, td3
      tau=2.0              outlook horizon
      tau_D=${tau}         data horizon (episodes start with tau_D remaining)
      lam=1e-2 mu=1.0      PDE and boundary loss weights (lam=null: the paper's)
      episodes=5000        episodes per member
      seed=0 num_seeds=1   member k uses seed + k (an ensemble of num_seeds)
      device=cpu dtype=float32 threads=1
      progress=null        null: a bar on a terminal; true: always; false: never
      checkpoint_every=500 episodes between checkpoints
      snapshots=[]         episode counts E of the copies checkpoint_ep{E}.h5
      resume=PATH          continue from a checkpoint.h5
      overwrite=false      true: replace the results already in the run directory
      logger=none          tensorboard: live curves in the run dir (pip install
                           'pirl-cli[tensorboard]'; tensorboard --logdir outputs)
    """
    _forward("train", list(ctx.args), as_json)


@app.command(context_settings={"allow_extra_args": True, "ignore_unknown_options": True})
def evaluate(
    ctx: typer.Context,
    checkpoint: str = typer.Argument(..., metavar="CHECKPOINT", help="path of a checkpoint.h5"),
    as_json: bool = typer.Option(False, "--json", help="print one JSON document on stdout"),
) -> None:
    """Evaluate a checkpoint: `pirl evaluate CHECKPOINT [key=value ...] [--json]`.

    Per member and for the ensemble: the critic's estimate max_a Q([tau, x], a) on the system's
    critic set, Monte Carlo of its greedy policy, the exact Psi* (DP) and their MSEs; on the
    policy set the policy's mean beside Psi*'s. Writes evaluation.h5 beside the checkpoint.

    \b
    Settings (key=value):
      tau=null             outlook horizon (null: the checkpoint's)
      paths=1000           Monte Carlo paths per state of the critic set
      paths_policy=100     ... of the policy set (alias paths_paper100)
      seed=0               Monte Carlo seed
      integrator=euler     euler | rk4
      mc=true exact=true   the Monte Carlo and the exact (DP) references
      cache_dir=null       DP cache (null: $PIRL_CACHE_DIR or outputs/.cache/dp)
      regret_paths=0       > 0: the policy's gap split by steps to go
      critic_set=null policy_set=null   other evaluation sets of the system
      control_levels=null  the DP over a control grid (TD3 checkpoints: 11)
      policy_forward=fast  fast | exact: the simulated policies' network forward
      mc_noise=float32     float32 | float64: the dtype the noise is drawn in
      ensemble_rank=median median | q1 | value | medoid: a TD3 ensemble's pick
      td3_policy=null      actor | greedy: each TD3 member's control
      progress=null        null: a bar on a terminal; true: always; false: never
    """
    from pirl_cli.jobs.evaluate import evaluate_checkpoint, print_evaluation
    from pirl_cli.jobs.evaluation_settings import parse_settings

    try:
        settings = parse_settings(list(ctx.args))
        result = evaluate_checkpoint(checkpoint, **settings)
    except UserError as exc:
        fail(f"pirl evaluate: {exc}")
    if as_json:
        _emit_json(result)
    else:
        print_evaluation(result)


@app.command(context_settings=FORWARD)
def montecarlo(
    ctx: typer.Context,
    as_json: bool = typer.Option(False, "--json", help="print one JSON document on stdout"),
) -> None:
    """Monte Carlo safety probability of a policy: `pirl montecarlo [OVERRIDES] [--json]`.

    Prints the estimate per policy (mean over the set +- its standard error) and where the files
    are; states the estimated memory and time first. Writes montecarlo.h5 and a heatmap PNG in
    the run directory; --json gives mean, se_mean and the values on the set.

    \b
    Settings (Hydra overrides of conf/montecarlo.yaml):
      system=beard         the system (conf/system/*.yaml)
      policy=nominal       nominal | checkpoint | optimal | constant | random
      checkpoint=PATH      policy=checkpoint: a checkpoint.h5
      member=null          policy=checkpoint: null (all), an index, or ensemble
      policy_forward=fast  policy=checkpoint: fast | exact network forward
      mc_noise=float32     float32 | float64: the dtype the noise is drawn in
      ensemble_rank=median TD3 member=ensemble: median|q1|value|medoid (evaluate)
      td3_policy=null      TD3: actor | greedy (evaluate)
      u=0.0                policy=constant: the control
      control_levels=null  policy=optimal: the DP over a control grid
      grid=null            an evaluation set (null: the policy set), or custom
      box=null resolution=null   grid=custom: [[lo,hi],...] and points per axis
      paths=100            paths per start state
      tau=2.0 seed=0       horizon (a whole number of dt steps) and seed
      integrator=euler substeps=10   euler | rk4 (rk4 substeps per dt)
      threads=null plot=true progress=null
    """
    _forward("montecarlo", list(ctx.args), as_json)


@app.command(context_settings=FORWARD)
def solve(
    ctx: typer.Context,
    as_json: bool = typer.Option(False, "--json", help="print one JSON document on stdout"),
) -> None:
    """Exact maximal safety probability by dynamic programming: `pirl solve [OVERRIDES]`.

    Prints the mean of Psi* on every evaluation set of the system and where the files are;
    states the grid, the estimated memory and time first. Writes solution.h5 (V_n for
    n = 0..N, greedy tables) and a heatmap; --json gives mean_<set> and sets.<set>.

    \b
    Settings (Hydra overrides of conf/solve.yaml):
      system=beard         any system with at most 3 state coordinates
      tau=2.0              horizon (a whole number of dt steps)
      integrator=euler     euler | rk4: the chain the DP solves
      resolution=null box=null   the DP grid (null: the defaults)
      control_levels=null  maximise over a grid of L values per control input
      convergence=false    true: grid refinement, boundary and Monte Carlo checks
      mc_paths=10000       paths per state of the Monte Carlo cross-check
      cache=true cache_dir=null   reuse cached solutions
      threads=null plot=true progress=null seed=0
    """
    _forward("solve", list(ctx.args), as_json)


@app.command(context_settings={"allow_extra_args": True, "ignore_unknown_options": True})
def compare(
    ctx: typer.Context,
    as_json: bool = typer.Option(False, "--json", help="print one JSON document on stdout"),
) -> None:
    """Compare runs: `pirl compare RUN_OR_SWEEP_DIR... [out=DIR] [window=500] [--json]`.

    Groups the runs by the config keys that differ between them and reports mean +- std over
    seeds (ensemble members count as seeds) of every metric: unsafe training episodes, final
    return, and the evaluation metrics of `pirl evaluate`. An evaluation.h5 that is not of its
    run's current checkpoint.h5 is left out and counted in the column "stale". Writes
    comparison.h5, comparison.md and learning_curves.png into out.

    \b
    Settings (key=value):
      out=DIR              default outputs/compare/DATE/TIME
      window=500           moving-mean window of the learning curves
      progress=null        null: a bar on a terminal; true: always; false: never
    """
    from pirl_cli.reports.compare import compare as run_compare
    from pirl_cli.reports.compare import print_comparison

    paths = [a for a in ctx.args if "=" not in a]
    settings = dict(a.split("=", 1) for a in ctx.args if "=" in a)
    try:
        unknown = set(settings) - {"out", "window", "progress"}
        if unknown:
            raise ValueError(f"unknown setting {sorted(unknown)[0]!r}; allowed: out, window, "
                             f"progress")
        if not paths:
            raise ValueError("give at least one run or sweep directory")
        try:
            window = int(settings.get("window", 500))
        except ValueError:
            raise ValueError(f"window={settings['window']!r} is invalid: need an integer")\
                from None
        result = run_compare(paths, out=settings.get("out"), window=window,
                             progress=settings.get("progress"))
    except UserError as exc:
        fail(f"pirl compare: {exc}")
    if as_json:
        _emit_json(result)
    else:
        print_comparison(result)


@app.command(context_settings={"allow_extra_args": True, "ignore_unknown_options": True})
def plot(
    ctx: typer.Context,
    as_json: bool = typer.Option(False, "--json", help="print one JSON document on stdout"),
) -> None:
    """Redraw a run's figures: `pirl plot RUN_OR_CKPT [out=DIR] [window=50] [--json]`.

    From the saved files only (no training, no simulation): critic, policy, Monte Carlo,
    truth and error maps on the critic set (evaluation.h5), learning curves (metrics.h5);
    axes named by the system's state_names.

    \b
    Settings (key=value):
      out=DIR              default: the run directory
      window=50            moving-mean window of the learning curves
    """
    from pirl_cli.jobs.plot import parse_settings, plot_run, print_plot

    def run() -> dict:
        target, kw = parse_settings(list(ctx.args))
        return plot_run(target, **kw)

    _report("plot", as_json, run, print_plot)


@app.command(context_settings={"allow_extra_args": True, "ignore_unknown_options": True})
def export(
    ctx: typer.Context,
    checkpoint: str = typer.Argument(..., metavar="CHECKPOINT", help="path of a checkpoint.h5"),
    as_json: bool = typer.Option(False, "--json", help="print one JSON document on stdout"),
) -> None:
    """Export the ensemble: `pirl export CHECKPOINT [out=PATH] [format=...] [--json]`.

    A TorchScript module a controller loads without pirl (torch.jit.load): forward(s) with
    s [B, 1 + n] float64 (remaining horizon h, then the state) returns (safety [B],
    control [B, m]), the ensemble's critic and its greedy (DQN) or actor (TD3) policy.

    \b
    Settings (key=value):
      out=PATH             default: policy.pt beside the checkpoint
      format=torchscript   the one format (TorchScript, torch.jit.load)
      ensemble_rank=median TD3: median | q1 | value | medoid (see evaluate)
      td3_policy=null      TD3: actor | greedy (see evaluate)
    """
    from pirl_cli.jobs.export import export as run_export
    from pirl_cli.jobs.export import parse_settings, print_export

    _report("export", as_json, lambda: run_export(checkpoint, **parse_settings(list(ctx.args))),
            print_export)


@app.command(context_settings={"allow_extra_args": True, "ignore_unknown_options": True})
def merge(
    ctx: typer.Context,
    as_json: bool = typer.Option(False, "--json", help="print one JSON document on stdout"),
) -> None:
    """Join runs into one ensemble: `pirl merge CKPT CKPT ... out=DIR [--json]`.

    Runs of one config with consecutive seeds (say seed=0 num_seeds=4 and seed=4
    num_seeds=4, trained side by side) become the checkpoint of seed=0 num_seeds=8,
    the same arrays and records: it evaluates and resumes as that run.

    \b
    Settings (key=value):
      out=DIR              the merged run's directory (checkpoint.h5, metrics.h5)
      overwrite=false      true: replace the results already in DIR
    """
    from pirl_cli.jobs.merge import merge_checkpoints, parse_settings, print_merge

    def run() -> dict:
        paths, kw = parse_settings(list(ctx.args))
        return merge_checkpoints(paths, **kw)

    _report("merge", as_json, run, print_merge)


def _campaign_settings(args: list[str]) -> tuple[dict[str, str], bool]:
    """A campaign's ``key=value`` settings and its ``quick`` flag (a stray word: one line)."""
    stray = [a for a in args if "=" not in a]
    if stray:
        raise ValueError(f"unexpected argument {stray[0]!r}; settings are key=value")
    settings = dict(a.split("=", 1) for a in args)
    return settings, settings.pop("quick", "false").lower() in ("1", "true", "yes")


def _set_ints(s, settings: dict[str, str], ints: tuple[str, ...]) -> None:
    """Pop the integer settings ``ints`` into ``s`` (``seed`` >= 0, the others >= 1)."""
    for key in [k for k in settings if k in ints]:
        val = settings.pop(key)
        try:
            setattr(s, key, int(val))
        except ValueError:
            raise ValueError(f"{key}={val!r} is invalid: need an integer") from None
        if getattr(s, key) < (0 if key == "seed" else 1):
            raise ValueError(f"{key}={val!r} is invalid: need a positive integer")


@app.command(context_settings={"allow_extra_args": True, "ignore_unknown_options": True})
def reproduce(
    ctx: typer.Context,
    as_json: bool = typer.Option(False, "--json", help="print one JSON document on stdout"),
) -> None:
    """Reproduce the paper's Figures 1-4: `pirl reproduce [quick=true] [out=DIR] [KEY=VALUE]`.

    Trains every setting (8 held-out seeds each, 1000-1007), evaluates every seed and the
    ensemble against Monte Carlo and the exact DP, and writes figures, reproduction.h5 and
    REPORT.md into out. Any other KEY=VALUE is a Hydra override for every training run
    (e.g. system.sigma=0.25).

    \b
    Settings (key=value):
      quick=false          true: 2 seeds and short budgets (a smoke test, minutes)
      out=DIR              default outputs/reproduction (or reproduction-quick)
      seeds=8 seed=1000    members per setting, the first seed
      episodes             episodes per run
      paths paths_paper100 paths_maps   Monte Carlo paths of the evaluations
      n_jobs               parallel jobs
      window=500           learning-curve window
      launcher=joblib      a hydra/launcher choice
      progress=null        null: a bar on a terminal; true: always; false: never
    """
    from pirl_cli.jobs import tasks
    from pirl_cli.reports.reproduce import Settings
    from pirl_cli.reports.reproduce import reproduce as run_reproduce

    ints = ("seeds", "seed", "episodes", "paths", "paths_paper100", "paths_maps", "n_jobs",
            "window")
    try:
        settings, quick = _campaign_settings(list(ctx.args))
        out = Path(settings.pop("out", "outputs/reproduction-quick" if quick
                                else "outputs/reproduction"))
        s = Settings.quick(out) if quick else Settings(out=out)
        s.launcher = settings.pop("launcher", s.launcher)
        s.progress = settings.pop("progress", None)
        _set_ints(s, settings, ints)
        extra = [f"{k}={v}" for k, v in settings.items()]
        s.extra = tuple(extra)
        # the sweeps' overrides, checked before anything runs (every +experiment's variant)
        for experiment in ("fig4", "baselines"):
            tasks.prevalidate("train", ["-m", f"+experiment={experiment}",
                                        f"hydra/launcher={s.launcher}", *extra])
        result = run_reproduce(s)
    except UserError as exc:
        fail(f"pirl reproduce: {exc}")
    except RuntimeError as exc:
        fail(f"pirl reproduce: {exc}", code=1)
    if as_json:
        _emit_json(result)
    else:
        print(Path(result["report"]).read_text())


@app.command(context_settings={"allow_extra_args": True, "ignore_unknown_options": True})
def systems(
    ctx: typer.Context,
    as_json: bool = typer.Option(False, "--json", help="print one JSON document on stdout"),
) -> None:
    """Train and evaluate every shipped system: `pirl systems [quick=true] [KEY=VALUE]`.

    Each system with its documented default (`pirl train +experiment=NAME`, an ensemble of 8
    held-out seeds from 2000), evaluated against the exact DP (state dimension <= 3), its
    closed form where one exists, or Monte Carlo against the baseline controller (cart-pole).
    Writes REPORT.md and pictures into out. Any other KEY=VALUE is a Hydra override for every
    training run. `make controls` compares the algorithms (issue 13).

    \b
    Settings (key=value):
      quick=false          true: short budgets (a smoke test)
      out=DIR              default docs/systems (quick: outputs/systems-quick)
      systems=a,b          comma-separated experiments (default: all shipped)
      seeds=8 seed=2000    members per system, the first seed
      episodes             episodes per run
      paths paths_policy   Monte Carlo paths of the evaluations
      n_jobs               parallel jobs
      algorithms=a,b       each experiment trained by each (the same budget)
      control_levels=null  the exact reference over a control grid for every run
      merge=false          true: keep the other systems' rows in out/REPORT.md
      progress=null        null: a bar on a terminal; true: always; false: never
    """
    from pirl_cli.reports.systems import EXPERIMENTS, Settings
    from pirl_cli.reports.systems import run as run_systems

    ints = ("seeds", "seed", "episodes", "paths", "paths_policy", "n_jobs")
    try:
        settings, quick = _campaign_settings(list(ctx.args))
        out = Path(settings.pop("out", "outputs/systems-quick" if quick else "docs/systems"))
        s = Settings.quick(out) if quick else Settings(out=out)
        s.progress = settings.pop("progress", None)
        if "systems" in settings:
            s.systems = tuple(x for x in settings.pop("systems").split(",") if x)
            unknown = [x for x in s.systems if x not in EXPERIMENTS]
            if unknown:
                raise ValueError(f"unknown system {unknown[0]!r}; shipped: "
                                 f"{', '.join(EXPERIMENTS)}")
        if "algorithms" in settings:
            s.algorithms = tuple(x for x in settings.pop("algorithms").split(",") if x)
        s.merge = settings.pop("merge", "false").lower() in ("1", "true", "yes")
        if "control_levels" in settings:
            val = settings.pop("control_levels")
            if val not in ("null", "None", ""):
                if not val.isdigit() or int(val) < 2:
                    raise ValueError(f"control_levels={val!r} is invalid: need an integer >= 2 "
                                     f"(values per control input), or null")
                s.control_levels = int(val)
        _set_ints(s, settings, ints)
        s.extra = tuple(f"{k}={v}" for k, v in settings.items())
        from pirl_cli.jobs import tasks

        tasks.prevalidate("train", ["-m", f"+experiment={','.join(s.systems)}", *s.extra,
                                    *([f"algorithm={','.join(s.algorithms)}"]
                                      if s.algorithms else [])])
        result = run_systems(s)
    except UserError as exc:
        fail(f"pirl systems: {exc}")
    except RuntimeError as exc:
        fail(f"pirl systems: {exc}", code=1)
    if as_json:
        _emit_json(result)
    else:
        print(Path(result["report"]).read_text())


def main() -> None:  # pragma: no cover
    app()
