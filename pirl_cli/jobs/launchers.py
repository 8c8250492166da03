"""Hydra launchers beyond the base install, and pirl's side of submitit's checkpointing.

The base install runs sweeps with Hydra's ``basic`` and ``joblib`` launchers. Two optional
extras add cluster launchers: ``pip install 'pirl-cli[slurm]'`` (hydra-submitit-launcher:
``submitit_local``, ``submitit_slurm`` and pirl's preset ``slurm``) and ``pip install
'pirl-cli[ray]'`` (hydra-ray-launcher: ``ray``, ``ray_aws`` and pirl's preset ``ray_cluster``).
A launcher whose extra is not installed is a one-line error naming the ``pip install`` that
fixes it (:func:`check_available`), before anything runs.

Inside a submitit job, :class:`SubmititJob` makes a training run survive preemption and time
limits. Submitit's signal (USR2: SLURM sends it ``signal_delay_s`` before the time limit, and
submitit treats it as the sign of a preemption too, which SLURM announces with SIGTERM first)
makes :func:`pirl_cli.jobs.train.train` save a checkpoint and stop at the end of the current
episode; then submitit's own handler pickles the job again and requeues it. The requeued attempt
finds the checkpoint in its run directory (the same one: Hydra keeps the sweep directory's
timestamp in the pickled job) and continues from it with ``resume``, which is exact: a requeued
run ends with the same numbers as a straight one.
"""

from __future__ import annotations

import copy
import importlib.util
import signal
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
from omegaconf import DictConfig, OmegaConf, open_dict

_SUBMITIT = ("slurm", (("hydra_plugins.hydra_submitit_launcher", "hydra-submitit-launcher"),
                       ("submitit", "submitit")))
_RAY = ("ray", (("hydra_plugins.hydra_ray_launcher", "hydra-ray-launcher"), ("ray", "ray")))
# hydra/launcher choice -> (extra, the (module, distribution) pairs it needs)
EXTRAS: dict[str, tuple[str, tuple[tuple[str, str], ...]]] = {
    "submitit_local": _SUBMITIT, "submitit_slurm": _SUBMITIT, "slurm": _SUBMITIT,
    "ray": _RAY, "ray_aws": _RAY, "ray_cluster": _RAY,
}
# launchers whose jobs run on this machine (and so see its /tmp)
LOCAL_LAUNCHERS = {"basic", "joblib", "submitit_local"}
# how long a submitit job interrupted by SIGTERM/SIGINT waits for the USR2 of a preemption
SIGNAL_GRACE_S = 10.0


def _installed(module: str) -> bool:
    try:
        return importlib.util.find_spec(module) is not None
    except (ImportError, ValueError):  # a parent package missing, or a broken one
        return False


def missing_extra(launcher: str) -> str | None:
    """The one-line message for ``hydra/launcher=launcher`` if its extra is not installed."""
    if launcher not in EXTRAS:
        return None
    extra, needs = EXTRAS[launcher]
    missing = [dist for module, dist in needs if not _installed(module)]
    if not missing:
        return None
    return (f"hydra/launcher={launcher} needs the {extra} extra ({missing[0]} is not "
            f"installed): pip install 'pirl-cli[{extra}]'")


def requested_launcher(overrides: list[str]) -> str | None:
    """The ``hydra/launcher=NAME`` choice among ``overrides`` (the last one wins), if any."""
    choice = None
    for o in overrides:
        key, sep, value = o.partition("=")
        if sep and key.lstrip("+~") == "hydra/launcher":
            choice = value.strip().strip("'\"")
    return choice


def check_available(overrides: list[str]) -> None:
    """Raise a one-line ConfigError if the launcher asked for needs an extra not installed."""
    from pirl_cli.errors import ConfigError

    choice = requested_launcher(overrides)
    msg = missing_extra(choice) if choice else None
    if msg:
        raise ConfigError(msg)


def shares_tmp(launcher: str | None) -> bool:
    """Whether the jobs of ``launcher`` run on this machine (a local temp file reaches them)."""
    return launcher is None or launcher in LOCAL_LAUNCHERS


# --- submitit: requeue on preemption / time limit, continue from the checkpoint -------------
class Preempted(Exception):
    """Raised out of train() when its own signal handler cannot be reached (see progress)."""


class SubmititJob:
    """pirl's side of submitit's checkpointing, for one training job (see the module docstring).

    :meth:`current` returns one only inside a submitit job (submitit's signal handler is
    installed); it replaces that handler until :meth:`close` / :meth:`requeue`.
    """

    def __init__(self, requeue_handler: Callable, signum: int):
        # submitit's SignalHandler.checkpoint_and_try_requeue: pickles the job, requeues, exits
        self._requeue_handler = requeue_handler
        self.signum = signum
        self.preempted = False
        self._stopping = False
        signal.signal(signum, self._on_signal)

    @classmethod
    def current(cls) -> SubmititJob | None:
        if "submitit" not in sys.modules:  # a submitit job has imported it to unpickle the job
            return None
        from submitit.core.job_environment import JobEnvironment, SignalHandler

        try:
            signum = JobEnvironment._usr_sig()
        except RuntimeError:
            return None
        handler = signal.getsignal(signum)
        if not isinstance(getattr(handler, "__self__", None), SignalHandler):
            return None
        return cls(handler, signum)

    def _on_signal(self, signum, frame) -> None:  # noqa: ARG002
        self.preempted = True  # acted on at the end of the current episode (progress)

    def close(self) -> None:
        """Give submitit its signal handler back."""
        signal.signal(self.signum, self._requeue_handler)

    def progress(self, inner: Callable | None) -> Callable:
        """``train()``'s ``on_progress``: after a preemption signal, stop training as SIGTERM
        does (``train()``'s handler: finish the step, save the checkpoint, return)."""

        def update(trainer) -> None:
            if inner is not None:
                inner(trainer)
            if self.preempted and not self._stopping:
                self._stopping = True
                handler = signal.getsignal(signal.SIGTERM)
                owner = getattr(handler, "__self__", None)
                if not callable(handler) or type(owner).__module__.startswith("submitit"):
                    raise Preempted  # train()'s handler is not installed: resume from the last
                handler(self.signum, None)  # periodic checkpoint instead

        return update

    def wait_for_preemption(self, grace_s: float = SIGNAL_GRACE_S) -> bool:
        """After a SIGTERM/SIGINT stopped training: whether submitit's signal follows (SLURM
        preempts with SIGTERM, then the signal), waiting at most ``grace_s``."""
        deadline = time.monotonic() + grace_s
        while not self.preempted and time.monotonic() < deadline:
            time.sleep(0.05)
        return self.preempted

    def requeue(self) -> None:
        """Hand over to submitit: it pickles the job again and requeues it (SLURM: ``scontrol
        requeue``; submitit_local: its controller restarts the job), then exits. Raises
        ``submitit.core.utils.UncompletedJobError`` when the job may not be requeued (timed
        out ``max_num_timeout`` times)."""
        self.close()
        self._requeue_handler(self.signum, None)

    @staticmethod
    def continue_from(cfg: DictConfig, run_dir: str | Path,
                      overrides: list[str]) -> tuple[DictConfig, list[str], int | None]:
        """``(cfg, overrides, episodes)`` to continue an earlier attempt of this job.

        If ``run_dir`` holds a ``checkpoint.h5`` whose config is the one this job would write,
        the returned config resumes from it (``episodes``: the fewest any member has done);
        with no checkpoint ``cfg`` and ``overrides`` come back as they are (``episodes`` None).
        A checkpoint of another config is refused (ConfigError) rather than overwritten.
        """
        from pirl_cli.config import ConfigError, validate_train
        from pirl_cli.jobs.checkpoint import load_checkpoint, merge_resume

        ckpt = Path(run_dir) / "checkpoint.h5"
        if not ckpt.exists():
            return cfg, overrides, None
        stored_cfg, tree = load_checkpoint(ckpt)
        stored = OmegaConf.to_container(stored_cfg, resolve=True)
        # the config train() writes for this job: resolved, lam filled in, resume cleared
        job_cfg = cfg
        if cfg.resume:
            job_cfg = merge_resume(cfg, load_checkpoint(cfg.resume)[0], overrides)
        expected = OmegaConf.to_container(job_cfg, resolve=True)
        expected.update(lam=validate_train(job_cfg)["lam"], resume=None)
        if expected != stored:
            from pirl_cli.jobs.checkpoint import differences

            key = next((k for k in expected if expected[k] != stored.get(k)), "?")
            diff = differences(key, expected.get(key), stored.get(key), first="this job has",
                               second="checkpoint")
            raise ConfigError(f"{ckpt} is from another run ({diff}); give the sweep a new "
                              f"hydra.sweep.dir")
        resumed = copy.deepcopy(cfg)
        with open_dict(resumed):
            resumed.resume = str(ckpt)
        try:
            done = int(np.min(tree["episodes"]))
        except (KeyError, TypeError, ValueError):
            done = None
        # no overrides: the checkpoint's config is this job's (checked above), kept whole
        return resumed, [], done
