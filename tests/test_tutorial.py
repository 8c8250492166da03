"""The README's "Bring your own system" tutorial, run exactly as written (its files and its
commands, from the README itself), and the one-line errors of a system YAML of the wrong shape."""

from __future__ import annotations

import json
import os
import re
import shlex
import subprocess
import sys

import pytest
import yaml
from conftest import REPO, invoke_cli

BLOCK = re.compile(r"<!-- tutorial: (?P<name>\S+) -->\n```\w+\n(?P<body>.*?)```", re.S)


def _tutorial() -> dict[str, str]:
    blocks = {m["name"]: m["body"] for m in BLOCK.finditer((REPO / "README.md").read_text())}
    assert set(blocks) == {"my_system.py", "conf/system/double_integrator.yaml", "shell"}
    return blocks


def _write_files(tmp_path, blocks) -> None:
    for name, body in blocks.items():
        if name != "shell":
            (tmp_path / name).parent.mkdir(parents=True, exist_ok=True)
            (tmp_path / name).write_text(body)


def _pirl(tmp_path, args: list[str], timeout: float = 600) -> subprocess.CompletedProcess:
    env = dict(os.environ, PYTHONPATH=str(tmp_path), PYTHONUNBUFFERED="1")
    return subprocess.run([sys.executable, "-m", "pirl_cli", *args], cwd=tmp_path,
                          capture_output=True, text=True, timeout=timeout, env=env)


def test_the_readme_tutorial_runs_as_written(tmp_path):
    blocks = _tutorial()
    _write_files(tmp_path, blocks)
    commands = [ln.split("#")[0].strip() for ln in blocks["shell"].splitlines()]
    commands = [c for c in commands if c]
    assert commands[0] == "export PYTHONPATH=$PWD"  # what _pirl's environment does
    for cmd in commands[1:]:
        args = shlex.split(cmd)
        assert args[0] == "pirl"
        p = _pirl(tmp_path, args[1:] + ["--json"] if args[1] != "compare" else args[1:])
        assert p.returncode == 0, (cmd, p.stderr[-2000:])
    ev = tmp_path / "runs" / "di" / "evaluation.h5"
    assert ev.exists() and (tmp_path / "runs" / "di-exact" / "solution.h5").exists()
    assert (tmp_path / "runs" / "compare" / "comparison.md").exists()
    # the evaluation used the tutorial's own sets and found the exact solution
    p = _pirl(tmp_path, ["evaluate", "runs/di/checkpoint.h5", "paths=50", "paths_policy=5",
                         "--json"])
    doc = json.loads(p.stdout)
    assert doc["system"] == "double_integrator" and doc["exact"] == "dp"
    assert doc["critic_set"]["name"] == "coarse" and doc["policy_set"]["name"] == "fine"
    assert 0 < doc["ensemble"]["exact_mean_fine"] < 1


def _bad_yamls(base: dict) -> list[tuple[str, dict, str]]:
    def changed(**kw):
        y = dict(base)
        y.update(kw)
        return y

    return [
        ("actions of the wrong dimension", changed(actions=[[1.0, 0.0], [0.0, 1.0]]),
         "system.actions"),
        ("a domain of the wrong dimension", changed(omega_D=[[-1.0, 1.0]]), "system.omega_D"),
        ("an empty safe set", changed(omega_D=[[1.5, 2.0], [-1.0, 1.0]],
                                      omega_P=[[1.5, 2.0], [-1.0, 1.0]]), "safe set is empty"),
        ("an evaluation grid of the wrong dimension", changed(evaluation={
            "sets": {"g": {"grid": [[-1.0, 1.0, 5]]}}}), "system.evaluation"),
    ]


@pytest.mark.parametrize("case", range(4))
def test_a_system_yaml_of_the_wrong_shape_is_one_line(tmp_path, case):
    blocks = _tutorial()
    _write_files(tmp_path, blocks)
    base = yaml.safe_load(blocks["conf/system/double_integrator.yaml"])
    what, bad, needle = _bad_yamls(base)[case]
    (tmp_path / "conf" / "system" / "bad.yaml").write_text(yaml.safe_dump(bad))
    p = invoke_cli("train", "--config-dir", "conf", "system=bad", "episodes=1",
                   "hydra.run.dir=runs/bad", cwd=tmp_path, path=tmp_path)
    assert p.returncode == 2, (what, p.stderr)
    err = p.stderr.strip()
    assert needle in err and len(err.splitlines()) == 1 and "Traceback" not in err, what
    assert not (tmp_path / "runs" / "bad").exists()


def test_a_sigma_that_is_not_n_by_w_is_one_line(tmp_path):
    """A user's diffusion of the wrong shape (here 2 x 1 with noise_dim 2)."""
    blocks = _tutorial()
    _write_files(tmp_path, blocks)
    (tmp_path / "my_bad.py").write_text(
        "import torch\nfrom my_system import DoubleIntegrator\n\n\n"
        "class BadSigma(DoubleIntegrator):\n"
        "    @property\n    def sigma_diag(self):\n        return None\n\n"
        "    def diffusion(self, x, u):\n"
        "        return torch.zeros(*x.shape[:-1], 2, 1, dtype=x.dtype)\n")
    y = yaml.safe_load(blocks["conf/system/double_integrator.yaml"])
    y["_target_"] = "my_bad.BadSigma"
    (tmp_path / "conf" / "system" / "bad.yaml").write_text(yaml.safe_dump(y))
    p = invoke_cli("train", "--config-dir", "conf", "system=bad", "episodes=1",
                   "hydra.run.dir=runs/bad", cwd=tmp_path, path=tmp_path)
    assert p.returncode == 2, p.stderr
    err = p.stderr.strip()
    assert "system.sigma" in err and "2 x 2" in err and len(err.splitlines()) == 1
