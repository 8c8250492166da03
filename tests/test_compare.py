"""`pirl compare` groups runs by the settings that differ and aggregates over seeds."""

from __future__ import annotations

import json

import numpy as np
from conftest import make_cfg, run_cli

from pirl_cli.compare import moving_mean
from pirl_cli.trainer import train


def test_moving_mean():
    x = np.array([[1.0, 0.0, 1.0, 1.0]])
    np.testing.assert_allclose(moving_mean(x, 2), [[1.0, 0.5, 0.5, 1.0]])
    np.testing.assert_allclose(moving_mean(x, 10), [[1.0, 0.5, 2 / 3, 0.75]])


def test_two_settings_two_seeds_give_two_groups(tmp_path):
    runs = tmp_path / "runs"
    for algo in ("dqn", "pirl"):
        for seed in (0, 1):
            train(make_cfg(f"algorithm={algo}", f"seed={seed}", "episodes=6", "tau_D=0.3",
                           "progress=false"), runs / f"{algo}{seed}")
    out = tmp_path / "cmp"
    p = run_cli("compare", str(runs), f"out={out}", "window=3", "--json")
    assert p.returncode == 0, p.stderr
    doc = json.loads(p.stdout)
    assert len(doc["groups"]) == 2
    labels = sorted(g["label"] for g in doc["groups"])
    assert labels[0].startswith("algorithm=dqn") and labels[1].startswith("algorithm=pirl")
    for g in doc["groups"]:
        assert g["seeds"] == 2 and len(g["runs"]) == 2
        assert {"mean", "std"} <= set(g["unsafe_episodes"])
    for name in ("comparison.h5", "comparison.md", "learning_curves.png"):
        assert (out / name).exists()


def test_compare_missing_dir_is_one_line(tmp_path):
    p = run_cli("compare", str(tmp_path / "nope"))
    assert p.returncode == 2 and len(p.stderr.strip().splitlines()) == 1
