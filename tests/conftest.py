"""Shared test helpers: composing configs with Hydra's compose API, small test systems."""

from __future__ import annotations

import os
import subprocess
import sys
import tempfile
from pathlib import Path

import pytest
import torch
from hydra import compose, initialize_config_module

import pirl_cli  # noqa: F401  (MKL's strict reproducibility mode, pirl_cli/blas.py)
from pirl_cli.systems.base import System

REPO = Path(__file__).resolve().parent.parent
# DP solutions computed by tests go to a temporary cache, never into the repository's
# outputs/.cache (subprocesses inherit it through the environment)
os.environ["PIRL_CACHE_DIR"] = tempfile.mkdtemp(prefix="pirl-test-dp-cache-")


def make_cfg(*overrides: str):
    """The composed training config (conf/config.yaml) with ``overrides``."""
    with initialize_config_module("pirl_cli.conf", version_base="1.3"):
        return compose("config", overrides=list(overrides))


class ConstantDrift(System):
    """``dx = [0, c] dt`` (no noise), safe set ``|x2| < 1``; episodes start at ``(0, x2_0)``
    (or uniformly on ``omega_D`` when given)."""

    state_dim = 2
    noise_dim = 2
    control_dim = 1

    def __init__(self, c: float, x2_0: float, dt: float = 0.1, omega_D=None):
        super().__init__("constant_drift", dt, [-1.0, 0.0, 1.0],
                         omega_D or [[0.0, 0.0], [x2_0, x2_0]], [[-1.5, 1.5], [-0.9, 0.9]],
                         [[[-1.5, 1.5], [1.0, 1.0]], [[-1.5, 1.5], [-1.0, -1.0]]])
        self.c = c

    def drift(self, x, u):
        return torch.stack((torch.zeros_like(x[..., 0]), torch.full_like(x[..., 1], self.c)),
                           dim=-1)

    def diffusion(self, x, u):
        return torch.zeros(*x.shape[:-1], 2, 2, dtype=x.dtype)

    def signed_distance(self, x):
        return 1.0 - x[..., 1].abs()


def run_cli(*args: str, cwd: Path | None = None, timeout: float = 300
            ) -> subprocess.CompletedProcess:
    """Run ``python -m pirl_cli ARGS`` in a subprocess (no TTY: no progress bar)."""
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    return subprocess.run([sys.executable, "-m", "pirl_cli", *args], cwd=cwd or REPO,
                          capture_output=True, text=True, timeout=timeout, env=env)


def invoke_cli(*args: str, cwd: Path | None = None, path: Path | None = None
               ) -> subprocess.CompletedProcess:
    """Run ``pirl ARGS`` in this process (typer's runner) and return what :func:`run_cli`
    returns: exit status, stdout, stderr. For commands that stop at validation (a refused
    setting, a bad file, a system YAML of the wrong shape): a subprocess would spend most of its
    time importing torch. ``cwd`` is the working directory, ``path`` a folder put first on
    ``sys.path`` (a user's own modules; both restored afterwards)."""
    from typer.testing import CliRunner

    from pirl_cli.cli import app

    old_cwd, old_path = Path.cwd(), list(sys.path)
    try:
        if cwd is not None:
            os.chdir(cwd)
        if path is not None:
            sys.path.insert(0, str(path))
        result = CliRunner().invoke(app, list(args))
    finally:
        os.chdir(old_cwd)
        sys.path[:] = old_path
    code = result.exit_code if result.exception is None or isinstance(
        result.exception, SystemExit) else 1
    return subprocess.CompletedProcess(["pirl", *args], code, result.stdout, result.stderr)


@pytest.fixture
def cfg_factory():
    return make_cfg
