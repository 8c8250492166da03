"""Hydra tasks behind the run-producing commands, and validation before they launch.

Each task is a module-level ``@hydra.main`` function (picklable for the submitit launcher). A
task writes ``result.json`` into its run directory and appends the same document as one line to
the file named by ``$PIRL_RESULTS_FILE`` (set by the CLI), which is how the CLI collects the
results of every job of a sweep, whichever launcher ran them. Under a submitit launcher the
training task also continues an earlier attempt's checkpoint and turns submitit's preemption
signal into save-and-requeue (:class:`pirl_cli.jobs.launchers.SubmititJob`).
"""

from __future__ import annotations

import json
import logging
import os
import re
import signal
import sys
import tempfile
from collections.abc import Callable
from pathlib import Path

import hydra
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig, OmegaConf, open_dict

from pirl_cli.config import register_schema
from pirl_cli.errors import UserError, one_line
from pirl_cli.jobs.rundir import check_fresh, discard_if_unused
from pirl_cli.storage import atomic_write_bytes

# conf/config.yaml names the schema (pirl_schema): in Hydra's ConfigStore before any task runs
register_schema()

log = logging.getLogger("pirl")  # Hydra's job logging: stderr and the run's TASK.log
RESULTS_ENV = "PIRL_RESULTS_FILE"
NEW_DIRS_ENV = "PIRL_NEW_RUN_DIRS"  # 1: the launch creates the run dirs (see discard_if_unused)
LAUNCH: dict = {"new_dirs": False}  # what the last prevalidate found out about the launch
CONFIG_MODULE = "pirl_cli.conf"
CONFIG_PATH = f"pkg://{CONFIG_MODULE}"
# Hydra flags that take a value, and flags after which nothing is launched
_VALUE_FLAGS = {"--cfg", "-c", "--package", "-p", "--info", "-i", "--config-path", "-cp",
                "--config-name", "-cn", "--config-dir", "-cd", "--experimental-rerun"}
_INFO_CHOICES = {"all", "config", "defaults", "defaults-tree", "plugins", "searchpath"}
_NO_RUN_FLAGS = {"--cfg", "-c", "--info", "-i", "--hydra-help", "--help", "-h",
                 "--shell-completion", "-sc", "--config-path", "-cp", "--config-name", "-cn",
                 "--experimental-rerun"}
_CONFIG_DIR_FLAGS = {"--config-dir", "-cd"}  # an extra config directory (the user's systems)


def _record(doc: dict, run_dir: str | None) -> None:
    text = json.dumps(doc, default=str)
    if run_dir is not None and "error" not in doc:
        atomic_write_bytes(Path(run_dir) / "result.json", (text + "\n").encode())
    target = os.environ.get(RESULTS_ENV)
    if target:
        try:  # the job's number in its sweep: the CLI lists the runs in that order
            text = json.dumps({**doc, "_job": int(HydraConfig.get().job.num)}, default=str)
        except Exception:  # a single run (no number), or no Hydra job at all
            pass
        with open(target, "a") as fh:  # one short O_APPEND write per job
            fh.write(text + "\n")


def _progress_callback(cfg: DictConfig) -> tuple[Callable | None, Callable[[], None]]:
    """The training run's progress on stderr (:mod:`pirl_cli.progress`: a bar on a terminal,
    plain lines with ``progress=true`` elsewhere): episodes of the slowest member out of
    ``episodes``, the ETA, and the mean return and epsilon of the last 500 episodes."""
    from pirl_cli.progress import Progress

    bar = Progress("train", int(cfg.episodes), setting=cfg.progress, unit="episodes")

    def update(trainer) -> None:
        if not bar.enabled:  # the run's log still gets every tenth
            bar.update(int(trainer.episodes_done.min()))
            return
        recs = [r[-500:] for r in trainer.records if r]
        n = sum(len(r) for r in recs)
        ret = sum(x[0] for r in recs for x in r) / max(1, n)
        bar.update(int(trainer.episodes_done.min()),
                   f"return {ret:.3f} eps {float(trainer.epsilon.mean()):.2f}")

    return update, bar.close


@hydra.main(config_path=CONFIG_PATH, config_name="config", version_base="1.3")
def train_task(cfg: DictConfig) -> None:
    from pirl_cli.jobs.launchers import Preempted, SubmititJob
    from pirl_cli.jobs.tensorboard import chain, training_logger
    from pirl_cli.jobs.train import NonFiniteLoss, train

    hc = HydraConfig.get()
    run_dir = hc.runtime.output_dir
    overrides = list(hc.overrides.task)
    update, stop = _progress_callback(cfg)
    job = SubmititJob.current()  # None unless a submitit launcher runs this job
    try:
        if job is not None:  # a requeued attempt continues from its checkpoint
            cfg, overrides, done = job.continue_from(cfg, run_dir, overrides)
            if done is not None:
                log.info(f"pirl: continuing from {run_dir}/checkpoint.h5 (an earlier attempt of "
                         f"this job, {done} episodes done)")
            update = job.progress(update)
        # never two runs in one directory (issue 22 item 1), whichever launcher runs the job:
        # refused, or emptied with overwrite=true; a resume in place continues the run
        check_fresh(run_dir, overwrite=bool(cfg.overwrite), resume=cfg.resume)
        curves, close_curves = training_logger(str(cfg.logger), run_dir)  # live curves
        try:
            result = train(cfg, run_dir, overrides, on_progress=chain(update, curves))
        finally:
            close_curves()
    except (*UserError, NonFiniteLoss) as exc:
        stop()
        if job is not None:
            job.close()
        _record({"error": one_line(exc), "run_dir": run_dir}, None)
        discard_if_unused(run_dir)  # refused before it wrote anything: no directory left
        return
    except Preempted:  # train()'s handler was out of reach: from the last periodic checkpoint
        stop()
        _requeue(job, run_dir)
        return
    stop()
    if job is not None:
        unfinished = result["episodes"] < int(cfg.episodes)
        if unfinished and (job.preempted or job.wait_for_preemption()):
            _requeue(job, run_dir)  # preempted or out of time: saved, continued by a new attempt
            return
        job.close()
        if unfinished:  # SIGINT/SIGTERM alone: cancelled, not preempted
            _record({"error": f"interrupted after {result['episodes']} of {cfg.episodes} "
                     f"episodes, checkpoint saved to {result['checkpoint']}; the same sweep "
                     f"(its hydra.sweep.dir) continues it", "run_dir": run_dir}, None)
            return
    _record(result, run_dir)
    log.info(summary_line(result))


def run_task(task_name: str, args: list[str]) -> list[dict]:
    """Validate ``args``, run the Hydra task ``task_name`` with them as ``sys.argv`` (so every
    Hydra feature works: overrides, ``-m``, launchers, ``hydra.run.dir``) and return its jobs'
    result documents in sweep order (a failed job's is ``{"error": ..., "run_dir": ...}``).

    A UserError (one line) for arguments refused before anything runs. The CLI prints the
    documents; the campaigns (``reproduce``, ``systems``) read them, in the same process (a
    launcher such as joblib runs the jobs in worker processes of its own).
    """
    from pirl_cli.jobs.launchers import shares_tmp

    LAUNCH["new_dirs"] = False
    launcher = prevalidate(task_name, args)
    # a refused job may remove its run directory only if this launch creates it (issue 22)
    extra = [f"hydra.job.name={task_name}",
             f"+hydra.job.env_set.{NEW_DIRS_ENV}={int(LAUNCH['new_dirs'])}"]
    results_dir = None
    if not shares_tmp(launcher):
        # jobs on other machines (SLURM, Ray): the results file on the shared filesystem (the
        # working directory's outputs/, like the run directories), named in the job's config
        results_dir = Path("outputs/.results").resolve()
        results_dir.mkdir(parents=True, exist_ok=True)
    fd, results_file = tempfile.mkstemp(prefix="pirl-results-", suffix=".jsonl",
                                        dir=results_dir)
    os.close(fd)
    # named in the job's own config (Hydra sets it in the job's process), not only inherited:
    # a launcher's reused workers (joblib's loky pool) keep the environment of an earlier sweep
    extra.append(f"+hydra.job.env_set.{RESULTS_ENV}={results_file}")
    old_argv, old_env = sys.argv, os.environ.get(RESULTS_ENV)
    os.environ[RESULTS_ENV] = results_file
    sys.argv = [f"pirl-{task_name}", *hydra_argv(args, extra)]
    try:
        TASKS[task_name]()
    except SystemExit as exc:
        if exc.code not in (0, None):
            raise
    finally:
        sys.argv = old_argv
        if old_env is None:
            os.environ.pop(RESULTS_ENV, None)
        else:
            os.environ[RESULTS_ENV] = old_env
    try:
        lines = Path(results_file).read_text().splitlines()
    finally:
        Path(results_file).unlink(missing_ok=True)
    docs = [json.loads(line) for line in lines if line.strip()]
    docs.sort(key=lambda d: d.pop("_job", 0))  # in sweep order, whichever job ended first
    return docs


def summary_line(result: dict) -> str:
    """One line on stderr at the end of a training run (also without a terminal)."""
    f = result["final"]
    return (f"pirl train: {result['members']} member(s) (seeds {result['seeds'][0]}.."
            f"{result['seeds'][-1]}), {result['episodes']} episodes in {result['wall_s']:.1f} s; "
            f"safe rate of the last 100 episodes {f['safe_rate_last100']:.3f}; "
            f"run dir {result['run_dir']}; checkpoint {result['checkpoint']}")


def _requeue(job, run_dir: str) -> None:
    """Let submitit requeue this job (it exits here); record an error if it may not."""
    try:
        job.requeue()
    except Exception as exc:  # submitit's UncompletedJobError: timed out too many times
        _record({"error": f"not requeued: {one_line(exc)} (the checkpoint is in {run_dir}; "
                 f"raise hydra.launcher.timeout_min or max_num_timeout)", "run_dir": run_dir},
                None)


def _run_job(job: Callable[[str, list[str]], dict]) -> None:
    """Run a ground-truth job in the Hydra run dir, recording its result or its error."""
    hc = HydraConfig.get()
    run_dir = hc.runtime.output_dir
    old_term = None
    try:  # SIGTERM as Ctrl-C: a killed job leaves no empty run directory
        old_term = signal.signal(signal.SIGTERM, _raise_interrupt)
    except ValueError:  # not the main thread (some launchers)
        pass
    try:
        result = job(run_dir, list(hc.overrides.task))
    except KeyboardInterrupt:
        discard_if_unused(run_dir)
        raise
    except UserError as exc:
        _record({"error": one_line(exc), "run_dir": run_dir}, None)
        discard_if_unused(run_dir)  # refused before it wrote anything: no directory left
        return
    finally:
        if old_term is not None:
            signal.signal(signal.SIGTERM, old_term)
    _record(result, run_dir)


def _raise_interrupt(signum, frame) -> None:  # noqa: ARG001
    raise KeyboardInterrupt


@hydra.main(config_path=CONFIG_PATH, config_name="montecarlo", version_base="1.3")
def montecarlo_task(cfg: DictConfig) -> None:
    from pirl_cli.jobs.montecarlo import run_montecarlo

    _run_job(lambda run_dir, ov: run_montecarlo(cfg, run_dir, ov))


@hydra.main(config_path=CONFIG_PATH, config_name="solve", version_base="1.3")
def solve_task(cfg: DictConfig) -> None:
    from pirl_cli.jobs.solve import run_solve

    _run_job(lambda run_dir, ov: run_solve(cfg, run_dir))


TASKS: dict[str, Callable[[], None]] = {"train": train_task, "montecarlo": montecarlo_task,
                                        "solve": solve_task}
CONFIG_NAMES = {"train": "config", "montecarlo": "montecarlo", "solve": "solve"}


# --- validation before launch -------------------------------------------------------------
def hydra_argv(args: list[str], extra: list[str]) -> list[str]:
    """``args`` + ``extra`` overrides, with Hydra's flags (and their values) first: Hydra's
    parser rejects a flag after an override (``seed=1 -m x=1,2``); users should not have to
    know that. A bare ``--info`` (optional value) goes last so it swallows no override."""
    flags, overrides, trailing = [], [], []
    for i, a in enumerate(args):
        prev = args[i - 1] if i else ""
        if prev in _VALUE_FLAGS and prev not in ("--info", "-i"):
            flags.append(a)
        elif prev in ("--info", "-i") and a in _INFO_CHOICES:
            flags.append(a)
        elif a in ("--info", "-i") and (i + 1 == len(args) or args[i + 1] not in _INFO_CHOICES):
            trailing.append(a)
        else:
            (flags if a.startswith("-") else overrides).append(a)
    return flags + overrides + extra + trailing


def _split_args(args: list[str]) -> tuple[list[str], bool]:
    """``(overrides, launches)``: the override strings, and whether Hydra will run a job. An
    extra config directory (``--config-dir DIR``) becomes the override
    ``hydra.searchpath=[file://DIR]``, so that validation composes what the job will."""
    overrides, launches, skip = [], True, None
    for a in args:
        if skip is not None:
            if skip in _CONFIG_DIR_FLAGS:
                overrides.append(f"hydra.searchpath=[file://{Path(a).resolve()}]")
            skip = None
            continue
        if a.startswith("-"):
            if a in _NO_RUN_FLAGS:
                launches = False
            if a in _VALUE_FLAGS:
                skip = a
            continue
        overrides.append(a)
    return overrides, launches


def _explain(exc: Exception) -> str:
    """One line for a Hydra / OmegaConf composition error."""
    from hydra.errors import MissingConfigException

    text = str(exc)
    if isinstance(exc, MissingConfigException):
        m = re.search(r"Could not find '([^']+)'", text)
        opts = re.findall(r"^\t([\w.-]+)\s*$", text, flags=re.M)
        if m and "/" in m.group(1):
            group, name = m.group(1).rsplit("/", 1)
            if group == "hydra/launcher":  # e.g. a preset whose plugin is not installed
                from pirl_cli.jobs.launchers import missing_extra

                if missing_extra(name):
                    return missing_extra(name)
            avail = f" (available: {', '.join(opts)})" if opts else ""
            return f"unknown {group} {name!r}{avail}"
    m = re.search(r"Could not override '([^']+)'", text)
    if m and exc.__cause__ is not None and "not in" in str(exc.__cause__):
        return (f"unknown key {m.group(1)!r}; see `pirl train --cfg job` for the keys "
                f"(add a new key with +{m.group(1)}=...)")
    msg = one_line(exc)
    lines = [ln.strip() for ln in text.splitlines() if ln.strip()]
    if msg.endswith(":") and len(lines) > 1:  # "In 'experiment/x': ... composing config:"
        msg = f"{msg} {lines[1]}"
        m = re.search(r"full_key: (\S+)", text)
        if m and m.group(1) not in msg:
            msg += f" (key {m.group(1)})"
    cause = exc.__cause__
    if cause is not None:
        msg = f"{msg}: {one_line(cause)}"
        m = re.search(r"full_key: (\S+)", str(cause))
        if m and m.group(1) not in msg:
            msg += f" (key {m.group(1)})"
    return msg


def _variants(overrides: list[str]) -> list[list[str]]:
    """Override lists covering every value of every sweep (others at their first value)."""
    from hydra.core.override_parser.overrides_parser import OverridesParser

    try:
        parsed = OverridesParser.create().parse_overrides(overrides)
    except Exception as exc:  # OverrideParseException and friends
        raise ValueError(f"cannot parse overrides: {one_line(exc)}") from None
    choices = []
    for o, text in zip(parsed, overrides, strict=True):
        if o.is_sweep_override():
            key = o.get_key_element()
            try:
                vals = [f"{key}={v}" for v in o.sweep_string_iterator()]
            except Exception:
                vals = []
            choices.append(vals[:64] if vals else None)
        else:
            choices.append([text])
    base = [c[0] for c in choices if c]
    out = [base]
    for i, c in enumerate(choices):
        if not c or len(c) < 2:
            continue
        pos = sum(1 for cc in choices[:i] if cc)
        for v in c[1:]:
            var = list(base)
            var[pos] = v
            out.append(var)
    return out[:128]


def compose(config_name: str, overrides: list[str],
            choices: dict | None = None) -> DictConfig:
    """Compose one config with Hydra's compose API; errors become ``ValueError`` one-liners.
    ``choices``, if given, receives Hydra's config-group choices (``hydra/launcher``, ...)."""
    from hydra import compose as hydra_compose
    from hydra import initialize_config_module

    try:
        with initialize_config_module(CONFIG_MODULE, version_base="1.3"):
            # with Hydra's own config, so hydra/launcher=... and hydra.* keys are checked too
            cfg = hydra_compose(config_name, overrides=overrides, return_hydra_config=True)
            if choices is not None:
                choices.update(cfg.hydra.runtime.choices)
                for key in ("run.dir", "sweep.dir"):  # where the job(s) will write
                    try:
                        choices[f"hydra.{key}"] = str(OmegaConf.select(cfg.hydra, key))
                    except Exception:  # an interpolation only a running job resolves
                        choices[f"hydra.{key}"] = None
            with open_dict(cfg):
                del cfg["hydra"]
            return cfg
    except Exception as exc:
        raise ValueError(_explain(exc)) from None


def prevalidate(task_name: str, args: list[str]) -> str | None:
    """Compose and validate every variant of ``args``; raise a UserError with one line.
    Returns the ``hydra/launcher`` choice (None when ``args`` launch nothing)."""
    from pirl_cli.jobs.launchers import check_available

    overrides, launches = _split_args(args)
    check_available(overrides)  # a launcher whose extra is missing: say which pip install
    if not launches:
        return None
    choices: dict = {}
    first = None
    for variant in _variants(overrides):
        cfg = compose(CONFIG_NAMES[task_name], variant, choices)
        VALIDATORS[task_name](cfg, variant)
        if first is None:
            first = (cfg, dict(choices))
    launcher = choices.get("hydra/launcher")
    if first is not None:  # where the job(s) will write: new directories may be discarded
        multirun = any(a in ("-m", "--multirun") for a in args)
        target = first[1].get("hydra.sweep.dir" if multirun else "hydra.run.dir")
        LAUNCH["new_dirs"] = bool(target) and not Path(target).exists()
    if task_name == "train" and first is not None and not str(launcher).startswith(
            ("submitit", "slurm")):  # a submitit sweep rerun continues its jobs in place
        from pirl_cli.jobs.rundir import preflight

        cfg, dirs = first
        preflight(dirs.get("hydra.run.dir"), dirs.get("hydra.sweep.dir"),
                  multirun=any(a in ("-m", "--multirun") for a in args),
                  overwrite=bool(cfg.overwrite), resume=cfg.resume)
    return launcher


def _validate_train(cfg: DictConfig, overrides: list[str]) -> None:
    from pirl_cli.config import validate_train
    from pirl_cli.jobs.tensorboard import check_logger

    check_logger(str(cfg.logger))  # logger=tensorboard without the extra: which pip install

    if cfg.resume:  # the whole restore (file, config, every part of the state), writing nothing
        from pirl_cli.jobs.train import prepare

        prepare(cfg, overrides)
        return
    validate_train(cfg)


def _validate_horizon(cfg: DictConfig, system) -> None:
    from pirl_cli.config import ConfigError, whole_steps

    if not float(cfg.tau) > 0:
        raise ConfigError(f"tau={cfg.tau!r} is invalid: the outlook horizon must be > 0")
    whole_steps(float(cfg.tau), system.dt, "tau")


def _validate_montecarlo(cfg: DictConfig, overrides: list[str]) -> None:
    from pirl_cli.config import ConfigError
    from pirl_cli.jobs.montecarlo import POLICIES, noise_setting, set_from_cfg
    from pirl_cli.systems.build import build_system
    from pirl_cli.truth.montecarlo import INTEGRATORS

    if cfg.policy not in POLICIES:
        raise ConfigError(f"policy={cfg.policy!r} is invalid: use one of {', '.join(POLICIES)}")
    if int(cfg.paths) < 1:
        raise ConfigError(f"paths={cfg.paths!r} is invalid: need at least 1 path per start")
    if cfg.integrator not in INTEGRATORS:
        raise ConfigError(f"integrator={cfg.integrator!r} is invalid: use one of "
                          f"{', '.join(INTEGRATORS)}")
    noise_setting(cfg.get("mc_noise"))
    from pirl_cli.jobs.ensemble_rules import rank_setting, td3_policy_setting

    rank_setting(cfg.get("ensemble_rank"))
    if cfg.get("td3_policy") is not None:
        td3_policy_setting(cfg.get("td3_policy"))
    system = build_system(cfg.system)
    if cfg.policy == "checkpoint":
        from pirl_cli.jobs.critic import Critic

        if not cfg.checkpoint:
            raise ConfigError("policy=checkpoint needs checkpoint=PATH (a checkpoint.h5)")
        critic = Critic.load(cfg.checkpoint)
        system = critic.system
        member = cfg.get("member")
        if member is not None and member != "ensemble" and (
                not isinstance(member, int) or not 0 <= member < critic.K):
            raise ConfigError(f"member={member!r} is invalid: use null (every member), 0.."
                              f"{critic.K - 1} or ensemble")
    set_from_cfg(cfg, system)
    _validate_horizon(cfg, system)


def _validate_solve(cfg: DictConfig, overrides: list[str]) -> None:
    from pirl_cli.jobs.solve import validate_solve

    validate_solve(cfg)


VALIDATORS: dict[str, Callable[[DictConfig, list[str]], None]] = {
    "train": _validate_train, "montecarlo": _validate_montecarlo, "solve": _validate_solve}
