"""The errors a user can cause, and how the CLI reports them: one line, exit code 2."""

from __future__ import annotations

import sys

from .config import ConfigError
from .storage import StorageError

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
