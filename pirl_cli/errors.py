"""The errors a user can cause, and how the CLI reports them: one line, exit code 2."""

from __future__ import annotations

import sys


class ConfigError(Exception):
    """A bad setting; the message is one line saying what was wrong and how to fix it."""


class StorageError(Exception):
    """A file that cannot be used: missing, not HDF5, another tool's, or another version."""


UserError = (ConfigError, StorageError, ValueError)


def one_line(exc: BaseException | str) -> str:
    """The first non-empty line of an error message (Hydra's are multi-line)."""
    text = str(exc).strip()
    for line in text.splitlines():
        if line.strip():
            return line.strip()
    return exc.__class__.__name__ if isinstance(exc, BaseException) else "error"


def fail(message: str, code: int = 2) -> None:
    """Print ``message`` to stderr and exit with ``code`` (no traceback)."""
    print(message, file=sys.stderr)
    raise SystemExit(code)
