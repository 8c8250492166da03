"""``python -m pirl_cli`` is the ``pirl`` command."""

from .cli import app

app()
