"""The training job: ``train(cfg, run_dir) -> results``.

It reads the config once into the typed settings of its algorithm (:mod:`pirl_cli.learn.settings`),
builds that algorithm's ensemble run (DQN-PIRL, :mod:`pirl_cli.learn.dqn`; TD3-PIRL,
:mod:`pirl_cli.learn.td3`), resumes it from a checkpoint if asked, steps it until every member has
done ``episodes``, and writes on the way:

- ``checkpoint.h5`` and ``metrics.h5`` every ``checkpoint_every`` episodes of the slowest
  member and at the end (a periodic checkpoint holds every member where it is, with every
  record);
- ``checkpoint_ep{E}.h5`` for every ``E`` in ``snapshots``: each member cut out of the run
  when it had done exactly ``E`` episodes (what its standalone run holds after ``E``);
- on SIGINT / SIGTERM, a final checkpoint, then it returns.

Nothing non-finite is written: a NaN or infinite loss or weight stops the run with
:class:`~pirl_cli.learn.ensemble.NonFiniteLoss`, naming the term, the episode and the member, and
the last good checkpoint stays on disk.
"""

from __future__ import annotations

import math
import signal
import sys
import time
from collections.abc import Callable
from pathlib import Path

import h5py
import numpy as np
import torch
from omegaconf import DictConfig, OmegaConf

from pirl_cli.config import ConfigError, resolved_yaml, train_settings
from pirl_cli.errors import one_line
from pirl_cli.jobs.checkpoint import (
    RESUMABLE_KEYS,
    load_checkpoint,
    merge_resume,
    save_checkpoint,
    save_metrics,
)
from pirl_cli.learn.dqn import DQNTrainer
from pirl_cli.learn.ensemble import (
    LOSS_TERMS,
    EnsembleRun,
    NonFiniteLoss,
    member_slice,
    stack_members,
)
from pirl_cli.learn.settings import DQNSettings, TD3Settings
from pirl_cli.storage import METRIC_COLUMNS, arrays_to_records, common_episodes, records_to_arrays

__all__ = ["METRIC_COLUMNS", "NonFiniteLoss", "Trainer", "build_trainer", "load_checkpoint",
           "train"]


def trainer_class(settings: DQNSettings | TD3Settings) -> type[EnsembleRun]:
    """The ensemble run of the settings' algorithm family."""
    if isinstance(settings, TD3Settings):
        from pirl_cli.learn.td3 import TD3Trainer

        return TD3Trainer
    return DQNTrainer


def build_trainer(cfg: DictConfig, system=None) -> EnsembleRun:
    """The fresh ensemble run of a training config: checked and read once
    (:func:`pirl_cli.config.train_settings`; ``system`` replaces ``cfg.system``), then built
    by its algorithm family. ConfigError, one line, on a bad config."""
    settings = train_settings(cfg, system)
    return trainer_class(settings)(settings)


def Trainer(cfg: DictConfig, derived: dict | None = None) -> EnsembleRun:  # noqa: N802
    """The earlier entry point ``Trainer(cfg, validate_train(cfg))``: :func:`build_trainer`
    with the system of ``derived`` (a test's own system), for the callers that still use it."""
    return build_trainer(cfg, None if derived is None else derived["system"])


def _mean(a: np.ndarray) -> float:
    """Mean of the finite entries (NaN marks episodes without updates); NaN if none."""
    a = a[np.isfinite(a)]
    return float(a.mean()) if a.size else math.nan


class _Snapshots:
    """Members cut out of the run at ``E`` episodes each, written once all K have reached E.

    Until then the members already cut out are kept in memory, and saved with every checkpoint
    as ``.checkpoint_ep{E}.partial.h5`` in the run directory, so that a resumed run (from that
    directory's checkpoint) still completes the snapshot: a member's state after ``E`` episodes
    does not depend on when the run was interrupted.
    """

    def __init__(self, trainer: EnsembleRun, episodes: list[int], run_dir: Path,
                 config_yaml: str, resumed_from: Path | None):
        done = trainer.episodes_done.tolist()
        # a resumed run only takes the snapshots its members have not all passed
        self.wanted = {e for e in episodes if any(d < e for d in done)}
        self.trainer, self.run_dir, self.config_yaml = trainer, run_dir, config_yaml
        self.pending: dict[int, dict[int, tuple[dict, list]]] = {}
        if resumed_from is not None:
            for e in sorted(self.wanted):
                self._load_partial(resumed_from.parent / self._partial_name(e), e)
            self._complete()

    @staticmethod
    def _partial_name(e: int) -> str:
        return f".checkpoint_ep{e}.partial.h5"

    def after_step(self) -> None:
        tr = self.trainer
        for k in tr.take_ended():
            e = int(tr.episodes_done[k])
            if e in self.wanted:
                self.pending.setdefault(e, {})[k] = tr.member_state(k)
        self._complete()

    def _complete(self) -> None:
        K = self.trainer.K
        for e in [e for e, got in self.pending.items() if len(got) == K]:
            got = self.pending.pop(e)
            self._write(self.run_dir / f"checkpoint_ep{e}.h5", [got[k] for k in range(K)],
                        list(range(K)))
            self.wanted.discard(e)
            (self.run_dir / self._partial_name(e)).unlink(missing_ok=True)

    def save_partial(self) -> None:
        for e, got in self.pending.items():
            ks = sorted(got)
            self._write(self.run_dir / self._partial_name(e), [got[k] for k in ks], ks)

    def _write(self, path: Path, members: list[tuple[dict, list]], ks: list[int]) -> None:
        tr = self.trainer
        state = stack_members([m[0] for m in members])
        save_checkpoint(path, state, [m[1] for m in members], system=tr.system.name,
                        seeds=[tr.seeds[k] for k in ks], config_yaml=self.config_yaml)

    def _load_partial(self, path: Path, e: int) -> None:
        if not path.exists():
            return
        cfg, tree = load_checkpoint(path, members_of_run=True)
        with h5py.File(path, "r") as f:
            seeds = [int(s) for s in np.asarray(f.attrs["seeds"]).ravel()]
        if _run_keys(cfg) != _run_keys(OmegaConf.create(self.config_yaml)):
            return  # another run's
        records = arrays_to_records({**tree["metrics"]["episodes"],
                                     "counts": tree["metrics"]["counts"]})
        tr = self.trainer
        got = self.pending.setdefault(e, {})
        for i, seed in enumerate(seeds):
            k = tr.seeds.index(seed)
            if int(tr.episodes_done[k]) >= e:  # this run has passed E: take the saved member
                got[k] = (member_slice(_as_tensors(tree), i), records[i])


def prepare(cfg: DictConfig, overrides: list[str] | None = None
            ) -> tuple[DictConfig, EnsembleRun]:
    """The validated config and the trainer of a run, restored from ``cfg.resume`` if set (the
    checkpoint's config with the overrides checked against it, its state and records):
    everything that can fail on bad input, before anything is written. ConfigError or
    StorageError, one line, otherwise."""
    ckpt_tree = None
    if cfg.resume:
        ckpt_cfg, ckpt_tree = load_checkpoint(cfg.resume)
        cfg = merge_resume(cfg, ckpt_cfg, overrides or [])
    settings = train_settings(cfg)
    torch.set_num_threads(int(cfg.threads))
    trainer = trainer_class(settings)(settings)
    if ckpt_tree is not None:
        try:
            trainer.load(ckpt_tree)
            m = ckpt_tree["metrics"]
            trainer.records = arrays_to_records({**m["episodes"], "counts": m["counts"]})
            done = trainer.episodes_done.tolist()
            if [len(r) for r in trainer.records] != done:
                raise ValueError("its records do not match its episode counts")
            if np.asarray(ckpt_tree["episodes"]).tolist() != done:
                raise ValueError("its episodes dataset does not match its counters")
            trainer.check_finite(trainer.parameters())
        except (KeyError, ValueError, RuntimeError, TypeError, IndexError,
                NonFiniteLoss) as exc:
            raise ConfigError(f"resume={cfg.resume}: checkpoint does not match its config "
                              f"({one_line(exc)})") from None
    return cfg, trainer


def train(cfg: DictConfig, run_dir: str | Path, overrides: list[str] | None = None,
          on_progress: Callable[[EnsembleRun], None] | None = None) -> dict:
    """Train per ``cfg`` into ``run_dir``; return a summary (paths, counts, final metrics)."""
    t0 = time.perf_counter()
    run_dir = Path(run_dir)
    cfg, trainer = prepare(cfg, overrides)
    config_yaml = resolved_yaml(cfg, lam=trainer.lam, resume=None)
    episodes = int(cfg.episodes)
    ckpt_path, metrics_path = run_dir / "checkpoint.h5", run_dir / "metrics.h5"
    every = int(cfg.checkpoint_every)
    snapshots = _Snapshots(trainer, sorted({int(e) for e in cfg.snapshots}), run_dir,
                           config_yaml, Path(cfg.resume) if cfg.resume else None)
    next_ckpt = (int(trainer.episodes_done.min()) // every + 1) * every

    def save() -> None:
        trainer.check_finite(trainer.parameters())  # never write a broken checkpoint
        save_checkpoint(ckpt_path, trainer.state(), trainer.records, system=trainer.system.name,
                        seeds=trainer.seeds, config_yaml=config_yaml)
        save_metrics(metrics_path, trainer.records, seeds=trainer.seeds,
                     config_yaml=config_yaml)
        snapshots.save_partial()

    stop = {"signal": None}

    def _handler(signum, frame):  # noqa: ARG001
        stop["signal"] = signum

    old_handlers = {}
    for sig in (signal.SIGINT, signal.SIGTERM):
        try:
            old_handlers[sig] = signal.signal(sig, _handler)
        except ValueError:  # not the main thread (some launchers)
            pass
    try:
        while int(trainer.episodes_done.min()) < episodes:
            before = int(trainer.episodes_done.min())
            trainer.step(episodes)
            if trainer.ended:
                snapshots.after_step()
            done_min = int(trainer.episodes_done.min())
            if done_min != before:
                if on_progress is not None:
                    on_progress(trainer)
                if done_min >= next_ckpt and done_min < episodes:
                    save()
                    next_ckpt = (done_min // every + 1) * every
            if stop["signal"] is not None:
                break
        save()
    finally:
        for sig, h in old_handlers.items():
            signal.signal(sig, h)
    m = common_episodes(*_tables(trainer))
    last = slice(max(0, m["return"].shape[1] - 100), None)
    results = {
        "run_dir": str(run_dir),
        "checkpoint": str(ckpt_path),
        "metrics": str(metrics_path),
        "system": trainer.system.name,
        "members": trainer.K,
        "seeds": trainer.seeds,
        "episodes": int(trainer.episodes_done.min()),
        "updates": int(trainer.updates.sum()),
        "steps": trainer.global_step,
        "wall_s": time.perf_counter() - t0,
        "lam": trainer.lam,
        "mu": trainer.mu,
        "final": {
            "mean_return_last100": _mean(m["return"][:, last]),
            "safe_rate_last100": _mean(m["safe"][:, last]),
            "unsafe_episodes": int(sum(len(r) - sum(x[1] for x in r) for r in trainer.records)),
            **{f"loss_{t}": _mean(m[f"loss_{t}"][:, last]) for t in (*LOSS_TERMS, "total")},
        },
        "interrupted": stop["signal"] is not None,
    }
    if stop["signal"] is not None:
        results["resume_command"] = resume_command(ckpt_path, run_dir, episodes)
        print(f"pirl: interrupted by signal {stop['signal']} after {results['episodes']} of "
              f"{episodes} episodes; checkpoint saved to {ckpt_path}; continue it with: "
              f"{results['resume_command']}", file=sys.stderr)
    return results


def resume_command(ckpt_path: Path, run_dir: Path, episodes: int) -> str:
    """The command that continues an interrupted run in its own directory (exact: docs/design.md
    §7, resume)."""
    return (f"pirl train resume={ckpt_path} hydra.run.dir={run_dir} episodes={episodes}")


def _run_keys(cfg: DictConfig) -> dict:
    """The config without the keys a resume may change: equal for the runs of one member."""
    c = OmegaConf.to_container(cfg, resolve=True)
    return {k: v for k, v in c.items() if k not in RESUMABLE_KEYS}


def _as_tensors(tree: dict) -> dict:
    return {k: _as_tensors(v) if isinstance(v, dict) else torch.as_tensor(np.asarray(v))
            for k, v in tree.items() if not isinstance(v, str)}


def _tables(trainer: EnsembleRun) -> tuple[dict, np.ndarray]:
    arrays = records_to_arrays(trainer.records)
    counts = arrays.pop("counts")
    return arrays, counts
