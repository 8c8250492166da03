"""`pirl montecarlo`, `pirl solve` and the ground-truth part of `pirl evaluate` (subprocesses)."""

from __future__ import annotations

import json

import h5py
import numpy as np
import pytest
from conftest import run_cli


@pytest.fixture(scope="module")
def ckpt(tmp_path_factory):
    run = tmp_path_factory.mktemp("gt") / "run"
    p = run_cli("train", "episodes=20", "tau=0.5", "seed=1", "num_seeds=2",
                f"hydra.run.dir={run}")
    assert p.returncode == 0, p.stderr
    return run / "checkpoint.h5"


def _json(p):
    assert p.returncode == 0, p.stderr
    return json.loads(p.stdout)


def test_montecarlo_nominal_json(tmp_path):
    doc = _json(run_cli("montecarlo", "policy=nominal", "grid=eval10", "paths=200", "tau=0.5",
                        f"hydra.run.dir={tmp_path}", "--json"))
    for key in ("mean", "se_mean", "x1", "x2", "grid"):
        assert key in doc
    grid = np.asarray(doc["grid"])
    assert grid.shape == (10, 10) and 0 <= grid.min() and grid.max() <= 1
    assert abs(grid.mean() - doc["mean"]) < 1e-12 and doc["se_mean"] > 0
    assert (tmp_path / "montecarlo.h5").exists() and (tmp_path / "montecarlo.png").exists()
    with h5py.File(tmp_path / "montecarlo.h5") as f:
        assert f["probability"].shape == (1, 10, 10)
        assert "integrator: euler" in f.attrs["settings"]


def test_montecarlo_custom_grid_and_rk4(tmp_path):
    doc = _json(run_cli("montecarlo", "policy=constant", "u=0.5", "grid=custom",
                        "box=[[-1,1],[-0.5,0.5]]", "resolution=[4,3]", "paths=50", "tau=0.3",
                        "integrator=rk4", "plot=false", f"hydra.run.dir={tmp_path}", "--json"))
    assert np.asarray(doc["grid"]).shape == (3, 4)
    assert np.allclose(doc["x1"], [-1, -1 / 3, 1 / 3, 1]) and np.allclose(doc["x2"], [-0.5, 0, 0.5])


def test_montecarlo_checkpoint_members(tmp_path, ckpt):
    doc = _json(run_cli("montecarlo", "policy=checkpoint", f"checkpoint={ckpt}", "grid=eval10",
                        "paths=20", "tau=0.5", "plot=false", f"hydra.run.dir={tmp_path}",
                        "--json"))
    assert len(doc["members"]) == 2


def test_montecarlo_rejects_other_system(tmp_path, ckpt):
    p = run_cli("montecarlo", "policy=checkpoint", f"checkpoint={ckpt}", "system.sigma=0.5",
                "grid=eval10", "paths=20", "tau=0.5", f"hydra.run.dir={tmp_path / 'r'}")
    assert p.returncode == 2 and "trained on system" in p.stderr
    assert len(p.stderr.strip().splitlines()) == 1


@pytest.mark.parametrize("args, needle", [
    (["paths=0"], "paths=0 is invalid"), (["policy=magic"], "policy='magic' is invalid"),
    (["grid=custom", "box=[[1,0],[0,1]]", "resolution=3"], "empty box"),
    (["integrator=rk45"], "integrator='rk45' is invalid"), (["tau=0.33"], "whole number"),
    (["policy=checkpoint", "checkpoint=/nonexistent.h5"], "no such file"),
])
def test_montecarlo_bad_input(tmp_path, args, needle):
    p = run_cli("montecarlo", *args, f"hydra.run.dir={tmp_path / 'r'}")
    assert p.returncode == 2 and needle in p.stderr, p.stderr
    assert len(p.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "r").exists()


def test_solve_json(tmp_path):
    doc = _json(run_cli("solve", "tau=0.3", "resolution=[121,81]", "cache=false",
                        f"hydra.run.dir={tmp_path}", "--json"))
    assert 0 < doc["mean_eval10"] <= 1 and 0 < doc["mean_paper100"] <= doc["mean_eval10"]
    with h5py.File(tmp_path / "solution.h5") as f:
        assert f["V"].shape[0] == 4  # V_0 .. V_3


def test_evaluate_against_ground_truth(tmp_path, ckpt):
    doc = _json(run_cli("evaluate", str(ckpt), "paths=100", "paths_paper100=20",
                        "regret_paths=4", "--json"))
    assert doc["tau"] == 0.5 and len(doc["members"]) == 2
    for m in doc["members"]:
        for key in ("mse_critic_vs_mc", "mse_critic_vs_exact", "mse_policy_mc_vs_exact",
                    "policy_mc_mean_paper100", "exact_mean_paper100", "optimality_gap_paper100",
                    "critic_grid", "policy_mc_grid", "exact_grid"):
            assert key in m
        assert np.isclose(m["optimality_gap_paper100"],
                          m["exact_mean_paper100"] - m["policy_mc_mean_paper100"])
        c, e = np.asarray(m["critic_grid"]), np.asarray(m["exact_grid"])
        assert np.isclose(m["mse_critic_vs_exact"], np.mean((c - e) ** 2))
        # the regret decomposition sums to the same gap, up to both Monte Carlo errors
        assert len(m["regret_by_step"]) == doc["n_steps"] and min(m["regret_by_step"]) >= 0
        tol = 4 * np.hypot(m["regret_sum_se"], m["policy_mc_mean_paper100_se"]) + 2e-3
        assert abs(m["regret_sum"] - m["optimality_gap_paper100"]) < tol
    p = run_cli("compare", str(ckpt.parent), f"out={tmp_path / 'cmp'}", "--json")
    groups = _json(p)["groups"]
    assert groups[0]["seeds"] == 2 and "mse_critic_vs_mc" in groups[0]


def test_evaluate_bad_setting(ckpt):
    for arg, needle in (("paths=0", "paths=0 is invalid"), ("bogus=1", "unknown setting"),
                        ("tau=0.25", "whole number"), ("regret_paths=-1", "regret_paths=-1")):
        p = run_cli("evaluate", str(ckpt), arg)
        assert p.returncode == 2 and needle in p.stderr, p.stderr
