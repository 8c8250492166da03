"""Run directories that never mix two runs (issue 22 item 1).

- A training run refuses a directory that holds another run's results (:func:`check_fresh`),
  in one line, unless ``overwrite=true`` (the old results, evaluation files included, are
  removed first) or it continues the run in place (``resume=DIR/checkpoint.h5``, or a submitit
  job's requeued attempt). The CLI checks the directory before Hydra writes ``.hydra/`` into it
  (:func:`preflight`); the task checks again (every launcher, multirun included).
- A job refused after Hydra made its directory leaves none (:func:`discard_if_unused`): a
  directory holding only Hydra's ``.hydra/`` and the job's log is removed.
- Derived files record what they were computed from: ``evaluation.h5`` carries the sha256 of
  the checkpoint's bytes (:func:`file_sha256`; written by ``pirl evaluate``), which
  ``pirl compare`` checks.
"""

from __future__ import annotations

import hashlib
import os
import re
import shutil
from pathlib import Path

from pirl_cli.errors import ConfigError

# what runs leave in their directory (top level): results, evaluation, figures, live curves
RESULT_PATTERNS = ("checkpoint.h5", "checkpoint_ep*.h5", ".checkpoint_ep*.partial.h5",
                   "metrics.h5", "result.json", "evaluation.h5", "calibration*.png", "*.png",
                   "events.out.tfevents.*", "policy.pt", "policy.onnx", "montecarlo.h5",
                   "solution.h5")
_DATE_DIR = re.compile(r"^\d{4}-\d{2}-\d{2}$")


def result_files(run_dir: str | Path) -> list[Path]:
    """The results of a run found in ``run_dir`` (sorted; none for a missing directory)."""
    d = Path(run_dir)
    if not d.is_dir():
        return []
    found = {p for pat in RESULT_PATTERNS for p in d.glob(pat) if p.is_file()}
    return sorted(found)


def _continues(run_dir: Path, resume: str | None) -> bool:
    """Whether ``resume`` is a checkpoint inside ``run_dir`` (the run continued in place)."""
    if not resume:
        return False
    try:
        return Path(resume).resolve().parent == run_dir.resolve()
    except OSError:
        return False


def check_fresh(run_dir: str | Path, *, overwrite: bool = False,
                resume: str | None = None) -> list[Path]:
    """Refuse (ConfigError, one line) a ``run_dir`` holding another run's results; with
    ``overwrite`` remove them instead. Returns the files removed."""
    d = Path(run_dir)
    files = result_files(d)
    if not files or _continues(d, resume):
        return []
    if overwrite:
        for p in files:
            p.unlink(missing_ok=True)
        return files
    names = ", ".join(p.name for p in files[:3]) + (", ..." if len(files) > 3 else "")
    raise ConfigError(
        f"{d} holds another run's files ({names}); choose a new hydra.run.dir, continue it "
        f"with resume={d / 'checkpoint.h5'}, or replace it with overwrite=true")


def preflight(run_dir: str | None, sweep_dir: str | None, *, multirun: bool, overwrite: bool,
              resume: str | None) -> None:
    """The CLI's check before Hydra creates anything: the run directory of a single run, or
    every job directory of an existing sweep directory (a new sweep's job ``N`` would land in
    the old one's ``N/``). Nothing is removed here (``overwrite``: each job empties its own)."""
    if overwrite:
        return
    if not multirun:
        if run_dir:
            check_fresh(run_dir, resume=resume)
        return
    if sweep_dir and Path(sweep_dir).is_dir():
        for sub in sorted(p for p in Path(sweep_dir).iterdir() if p.is_dir()):
            if result_files(sub):
                raise ConfigError(
                    f"sweep directory {sweep_dir} holds earlier runs ({sub.name}/ has "
                    f"{result_files(sub)[0].name}); choose a new hydra.sweep.dir, or replace "
                    f"them with overwrite=true")


def discard_if_unused(run_dir: str | Path) -> bool:
    """Remove ``run_dir`` if it holds nothing but Hydra's ``.hydra/`` and ``*.log`` files (a
    job refused before it wrote anything), and its date folder if that is then empty. Returns
    whether it was removed. Only where the launch created the directory (``pirl`` sets
    ``$PIRL_NEW_RUN_DIRS=1`` in the job when its run or sweep directory did not exist): a
    ``hydra.run.dir`` that existed before is never removed."""
    d = Path(run_dir)
    if not d.is_dir() or os.environ.get("PIRL_NEW_RUN_DIRS") != "1":
        return False
    for p in d.iterdir():
        if p.name == ".hydra" and p.is_dir():
            continue
        if p.is_file() and p.suffix == ".log":
            continue
        return False
    shutil.rmtree(d, ignore_errors=True)
    parent = d.parent
    if _DATE_DIR.match(parent.name):
        try:
            parent.rmdir()  # only if empty
        except OSError:
            pass
    return True


def file_sha256(path: str | Path) -> str:
    """The sha256 (hex) of a file's bytes: what ``evaluation.h5``'s ``checkpoint_sha256``
    attribute records of the checkpoint it was computed from."""
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()
