"""The README's `pirl plot` / `pirl export` example (issue 22 items 5, 6), run as written."""

from __future__ import annotations

import os
import re
import shlex
import subprocess
import sys

from conftest import REPO

BLOCK = re.compile(r"<!-- example: plot-export -->\n```shell\n(?P<body>.*?)```", re.S)


def test_the_readme_plot_and_export_example_runs_as_written(tmp_path):
    m = BLOCK.search((REPO / "README.md").read_text())
    assert m is not None, "the README lost its plot-export example"
    commands = [c.strip() for c in m["body"].splitlines() if c.strip()]
    assert [shlex.split(c)[:2] for c in commands[:4]] == [
        ["pirl", "train"], ["pirl", "evaluate"], ["pirl", "plot"], ["pirl", "export"]]
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    for cmd in commands:
        args = shlex.split(cmd)
        argv = [sys.executable, "-m", "pirl_cli", *args[1:]] if args[0] == "pirl" else \
            [sys.executable, *args[1:]]
        assert args[0] in ("pirl", "python"), cmd
        p = subprocess.run(argv, cwd=tmp_path, capture_output=True, text=True, timeout=600,
                           env=env)
        assert p.returncode == 0, (cmd, p.stderr[-2000:])
    figures = {f.name for f in (tmp_path / "runs" / "example" / "figures").iterdir()}
    assert figures == {"critic.png", "policy.png", "policy_mc.png", "truth.png", "error.png",
                       "learning_curves.png"}
    assert (tmp_path / "runs" / "example" / "policy.pt").exists()
    # the last line printed (safety [1], control [1, 1]) as a tuple of two float64 tensors
    assert "dtype=torch.float64" in p.stdout and p.stdout.count("tensor(") == 2, p.stdout
