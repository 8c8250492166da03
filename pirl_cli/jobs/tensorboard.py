"""Live training curves: ``logger=tensorboard`` (issue 22 item 4).

Every metrics column (:data:`pirl_cli.storage.METRIC_COLUMNS`: return, safe, length, epsilon,
the loss terms, updates) of every member is written as a TensorBoard scalar
``member{k}/{column}`` at its episode number while the run trains, and the ensemble's mean over
the members as ``ensemble/{column}`` for every episode all members have done. The logdir is the
run directory, so ``tensorboard --logdir outputs`` shows every run (a sweep: one run per job).
Episodes without an update have no loss (NaN in ``metrics.h5``); those points are skipped.

The writer is TensorBoard's own (``torch.utils.tensorboard``, which needs the ``tensorboard``
package): the optional extra ``pip install 'pirl-cli[tensorboard]'``. Without it
``logger=tensorboard`` is a one-line error naming that install (:func:`check_logger`), before any
run directory exists.
"""

from __future__ import annotations

import importlib.util
import math
from collections.abc import Callable
from pathlib import Path

from pirl_cli.errors import ConfigError
from pirl_cli.storage import METRIC_COLUMNS

LOGGERS = ("none", "tensorboard")
INSTALL = "pip install 'pirl-cli[tensorboard]'"


def check_logger(logger: str) -> None:
    """A one-line ConfigError for an unknown ``logger`` or a missing extra."""
    if logger not in LOGGERS:
        raise ConfigError(f"logger={logger!r} is invalid: use none or tensorboard")
    if logger == "tensorboard" and importlib.util.find_spec("tensorboard") is None:
        raise ConfigError(f"logger=tensorboard needs the tensorboard extra (tensorboard is not "
                          f"installed): {INSTALL}")


class TensorBoardLogger:
    """Writes the records a run has added since the last call (see the module docstring)."""

    def __init__(self, run_dir: str | Path):
        from torch.utils.tensorboard import SummaryWriter

        self.writer = SummaryWriter(log_dir=str(run_dir))
        self.written: list[int] = []  # records written per member
        self.ensemble_written = 0  # episodes of the ensemble's mean written

    def __call__(self, trainer) -> None:
        records = trainer.records
        if not self.written:
            self.written = [0] * len(records)
        for k, rec in enumerate(records):
            for e in range(self.written[k], len(rec)):
                self._scalars(f"member{k}", rec[e], e + 1)
            self.written[k] = len(rec)
        common = min((len(r) for r in records), default=0)
        for e in range(self.ensemble_written, common):
            rows = [r[e] for r in records]
            mean = []
            for j in range(len(METRIC_COLUMNS)):
                vals = [float(row[j]) for row in rows if math.isfinite(float(row[j]))]
                mean.append(sum(vals) / len(vals) if vals else math.nan)
            self._scalars("ensemble", mean, e + 1)
        self.ensemble_written = max(self.ensemble_written, common)

    def _scalars(self, prefix: str, row, episode: int) -> None:
        for col, v in zip(METRIC_COLUMNS, row, strict=False):
            v = float(v)
            if math.isfinite(v):
                self.writer.add_scalar(f"{prefix}/{col}", v, episode)

    def close(self) -> None:
        self.writer.flush()
        self.writer.close()


def training_logger(logger: str, run_dir: str | Path
                    ) -> tuple[Callable | None, Callable[[], None]]:
    """``(on_progress, close)`` for ``logger`` (``(None, no-op)`` for ``none``)."""
    check_logger(logger)
    if logger == "none":
        return None, lambda: None
    tb = TensorBoardLogger(run_dir)
    return tb, tb.close


def chain(*callbacks: Callable | None) -> Callable | None:
    """One ``on_progress`` calling each given callback in turn (None if none is given)."""
    given = [c for c in callbacks if c is not None]
    if not given:
        return None

    def update(trainer) -> None:
        for c in given:
            c(trainer)

    return update
