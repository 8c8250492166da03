"""``python -m pirl_cli`` is the ``pirl`` command."""

from pirl_cli.cli import app

app()
