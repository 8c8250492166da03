"""The package's layers are contracts (issue 21; docs/design.md §7.1): import-linter checks the
contracts in pyproject.toml (layers, independence of learn/ and truth/, no cycles), and a
deliberate violation is caught (so the check can fail)."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent


def _lint(repo: Path) -> subprocess.CompletedProcess:
    """``lint-imports`` (the venv's) on the package in ``repo`` (its pyproject.toml's
    contracts)."""
    exe = Path(sys.executable).parent / "lint-imports"
    return subprocess.run([str(exe), "--no-logo", "--no-cache"], cwd=repo, capture_output=True,
                          text=True, env={"PYTHONPATH": str(repo), "PATH": "/usr/bin:/bin"})


def test_the_layer_contracts_hold():
    p = _lint(REPO)
    assert p.returncode == 0, p.stdout[-3000:] + p.stderr[-2000:]
    assert "3 kept, 0 broken" in p.stdout


def test_a_truth_module_importing_learn_breaks_the_contracts(tmp_path):
    """A copy of the package where the Monte Carlo imports the Q-network: two contracts
    break (layers: truth and learn are independent siblings; independence)."""
    copy = tmp_path / "repo"
    shutil.copytree(REPO / "pirl_cli", copy / "pirl_cli",
                    ignore=shutil.ignore_patterns("__pycache__"))
    shutil.copy(REPO / "pyproject.toml", copy / "pyproject.toml")
    mc = copy / "pirl_cli" / "truth" / "montecarlo.py"
    mc.write_text(mc.read_text() + "\nfrom pirl_cli.learn.model import EnsembleMLP  # noqa\n")
    p = _lint(copy)
    assert p.returncode != 0
    assert "pirl_cli.truth.montecarlo -> pirl_cli.learn.model" in p.stdout
    assert "learning and ground truth are independent BROKEN" in p.stdout


def test_every_package_folder_is_installed():
    """``[tool.setuptools] packages`` names every folder of the package (a folder left out is
    missing from a non-editable install: ``pip install .`` or a wheel), and every top-level
    module of ``pirl_cli`` sits in a layer of the contract."""
    import tomllib

    meta = tomllib.loads((REPO / "pyproject.toml").read_text())
    listed = set(meta["tool"]["setuptools"]["packages"])
    folders = {".".join(p.parent.relative_to(REPO).parts)
               for p in (REPO / "pirl_cli").rglob("__init__.py")}
    assert folders - listed == set()
    layers = " ".join(meta["tool"]["importlinter"]["contracts"][0]["layers"])
    top = {f"pirl_cli.{p.stem}" for p in (REPO / "pirl_cli").glob("*.py")
           if p.stem not in ("__init__", "__main__")}
    top |= {f"pirl_cli.{p.parent.name}" for p in (REPO / "pirl_cli").glob("*/__init__.py")}
    named = {w for w in layers.replace("|", " ").replace(":", " ").split()}
    assert top - named == set()
