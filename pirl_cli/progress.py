"""Progress of long work on stderr: a count, the elapsed time and an ETA (issue 22 item 2).

Every command that runs for more than a moment reports through :class:`Progress`:

- ``progress=null`` (the default, also ``auto``): a live bar when stderr is a terminal, nothing
  otherwise (a pipe or a log file gets the one summary line the command prints anyway);
- ``progress=true``: always; on a terminal the live bar, elsewhere one plain line at most every
  :data:`LINE_INTERVAL_S` seconds (and the first and the last), e.g.
  ``train: 120/500 (24%), 0:00:10 elapsed, ETA 0:00:32; return 0.81``;
- ``progress=false``: never.

The bar is laid out for 80 columns: a short label, a 20-column bar, ``done/total``, the ETA and a
short info text (cut to what the line leaves). Progress goes to stderr only, so ``--json``
leaves stdout to its one document. The plain lines, or else a line at every tenth of the work
(whatever ``progress`` says), also go to the run's log file (Hydra's ``TASK.log``) when a Hydra
job is running, so the log records how the run went.
"""

from __future__ import annotations

import logging
import math
import sys
import time
from typing import Any, TextIO

LINE_INTERVAL_S = 10.0  # plain lines (no terminal): at most one per this many seconds
BAR_REFRESH_S = 0.2  # the live bar: at most this often
_LIVE: list = []  # the live bar of this process, if any (a nested task stays quiet)


def wanted(setting: Any, stream: TextIO | None = None) -> bool:
    """Whether to show progress for a ``progress`` setting: true/false, or null/``auto``
    (only on a terminal). Strings ``true``/``false``/``yes``/``no``/``1``/``0`` are accepted
    (the untyped configs of ``pirl montecarlo`` and ``pirl solve``); anything else is a
    ConfigError naming the key."""
    from pirl_cli.errors import ConfigError

    stream = sys.stderr if stream is None else stream
    if setting is None or (isinstance(setting, str) and setting.lower() == "auto"):
        return _isatty(stream)
    if isinstance(setting, bool):
        return setting
    if isinstance(setting, str) and setting.lower() in ("true", "yes", "1", "false", "no", "0"):
        return setting.lower() in ("true", "yes", "1")
    if isinstance(setting, int) and setting in (0, 1):
        return bool(setting)
    raise ConfigError(f"progress={setting!r} is invalid: use true, false or null (auto: on a "
                      f"terminal only)")


def _isatty(stream: TextIO) -> bool:
    try:
        return bool(stream.isatty())
    except (AttributeError, ValueError):
        return False


def clock(seconds: float) -> str:
    """``H:MM:SS`` (``-:--:--`` when unknown)."""
    if not math.isfinite(seconds) or seconds < 0:
        return "-:--:--"
    s = int(round(seconds))
    return f"{s // 3600}:{s % 3600 // 60:02d}:{s % 60:02d}"


def human(seconds: float) -> str:
    """A duration for an estimate: ``42 s``, ``3.1 min``, ``2.5 h``, ``12.3 days``."""
    if not math.isfinite(seconds):
        return "unknown"
    for unit, size in (("days", 86400.0), ("h", 3600.0), ("min", 60.0)):
        if seconds >= 2 * size:
            return f"{seconds / size:.1f} {unit}"
    return f"{seconds:.0f} s"


def log_to_file(message: str) -> None:
    """Write ``message`` to the log files of the root logger only (Hydra's ``TASK.log``), not
    to its console handler: the live bar owns the terminal."""
    record = logging.LogRecord("pirl", logging.INFO, __file__, 0, message, None, None)
    for h in logging.getLogger().handlers:
        if isinstance(h, logging.FileHandler):
            try:
                h.handle(record)
            except Exception:  # a closed handler of an earlier job: the log is best effort
                pass


class Progress:
    """One task's progress: ``update(done, info)``, then ``close()`` (or use ``with``).

    ``total`` is the amount of work (episodes, backward steps, paths, runs); ``unit`` names it in
    the plain lines. ``setting`` is the command's ``progress`` value (see :func:`wanted`).
    """

    def __init__(self, label: str, total: int, *, setting: Any = None, unit: str = "",
                 stream: TextIO | None = None, interval_s: float = LINE_INTERVAL_S):
        self.label, self.total, self.unit = label, max(int(total), 0), unit
        self.stream = sys.stderr if stream is None else stream
        self.enabled = wanted(setting, self.stream)
        self.live = self.enabled and _isatty(self.stream)
        if self.live and _LIVE:  # one live display per process (rich): the outer bar shows it
            self.enabled = self.live = False
        self.interval_s = float(interval_s)
        self.t0 = time.monotonic()
        self.done, self.info = 0, ""
        self._last_line = -math.inf
        self._last_bar = -math.inf
        self._tenth = 0
        self._bar = self._task = None
        self._closed = False
        if self.live:
            self._start_bar()

    # --- the live bar (a terminal) ---------------------------------------------------------
    def _start_bar(self) -> None:
        from rich.console import Console
        from rich.progress import (
            BarColumn,
            MofNCompleteColumn,
            TextColumn,
            TimeRemainingColumn,
        )
        from rich.progress import Progress as RichProgress
        from rich.table import Column

        self._bar = RichProgress(
            TextColumn(self.label, style="bold"), BarColumn(bar_width=20), MofNCompleteColumn(),
            TextColumn("ETA"), TimeRemainingColumn(compact=True),
            TextColumn("{task.fields[info]}", markup=False,
                       table_column=Column(no_wrap=True, overflow="ellipsis")),
            console=Console(file=self.stream), transient=False, redirect_stdout=False,
            redirect_stderr=False)
        # what is left for the info text: label, bar (20), done/total, "ETA", H:MM:SS, spaces
        digits = len(str(self.total))
        fixed = len(self.label) + 20 + (2 * digits + 1) + 3 + 8 + 5
        self._info_width = max(0, self._bar.console.width - fixed - 1)
        self._task = self._bar.add_task(self.label, total=self.total or None, info="")
        self._bar.start()
        _LIVE.append(self)

    def _fit(self, info: str) -> str:
        """The info text cut to the columns the bar leaves (80 columns: about 30)."""
        w = self._info_width
        return info if len(info) <= w else (info[:w - 1] + "…" if w > 1 else "")

    # --- updates ---------------------------------------------------------------------------
    def eta_s(self) -> float:
        """Seconds left at the mean rate so far (NaN before any work is done)."""
        if self.done <= 0 or self.total <= 0:
            return math.nan
        elapsed = time.monotonic() - self.t0
        return elapsed / self.done * max(self.total - self.done, 0)

    def line(self) -> str:
        """The plain progress line (also what goes to the log file)."""
        pct = f" ({100.0 * self.done / self.total:.0f}%)" if self.total else ""
        unit = f" {self.unit}" if self.unit else ""
        info = f"; {self.info}" if self.info else ""
        return (f"{self.label}: {self.done}/{self.total}{unit}{pct}, "
                f"{clock(time.monotonic() - self.t0)} elapsed, ETA {clock(self.eta_s())}{info}")

    def update(self, done: int, info: str = "") -> None:
        """Set the work done so far (and the info text)."""
        if self._closed:
            return
        self.done, self.info = int(done), info
        plain = self.enabled and not self.live  # plain lines: each goes to the log as well
        tenth = int(10 * self.done / self.total) if self.total else 0
        if tenth > self._tenth:  # the run's log gets every tenth, shown on stderr or not
            self._tenth = tenth
            if not plain:
                log_to_file(self.line())
        if not self.enabled:
            return
        now = time.monotonic()
        final = self.total and self.done >= self.total
        if self.live:
            if now - self._last_bar >= BAR_REFRESH_S or final:
                self._last_bar = now
                self._bar.update(self._task, completed=self.done, info=self._fit(info))
            return
        if now - self._last_line >= self.interval_s or final:
            self._last_line = now
            text = self.line()
            print(text, file=self.stream, flush=True)
            log_to_file(text)

    def advance(self, n: int = 1, info: str | None = None) -> None:
        self.update(self.done + n, self.info if info is None else info)

    def close(self) -> None:
        """Stop the bar (the last state stays on the terminal)."""
        if self._closed:
            return
        self._closed = True
        if self._bar is not None:
            self._bar.update(self._task, completed=self.done, info=self._fit(self.info))
            self._bar.stop()
            if self in _LIVE:
                _LIVE.remove(self)

    def __enter__(self) -> Progress:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def callback(bar: Progress):
    """``progress(done, total)`` for the numerics' callbacks (Monte Carlo, DP)."""

    def update(done: int, total: int) -> None:  # noqa: ARG001  (the bar knows its total)
        bar.update(done)

    return update
