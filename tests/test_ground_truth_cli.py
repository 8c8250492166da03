"""`pirl montecarlo`, `pirl solve` and the ground-truth part of `pirl evaluate` (subprocesses)."""

from __future__ import annotations

import json

import h5py
import numpy as np
import pytest
from conftest import invoke_cli, run_cli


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
    for key in ("mean", "se_mean", "grid", "set"):
        assert key in doc
    assert doc["set"]["name"] == "eval10" and len(doc["grid"]["axes"]) == 2
    grid = np.asarray(doc["grid"]["values"])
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
    assert np.asarray(doc["grid"]["values"]).shape == (4, 3)  # axis order: [x1, x2]
    x1, x2 = doc["grid"]["axes"]
    assert np.allclose(x1, [-1, -1 / 3, 1 / 3, 1]) and np.allclose(x2, [-0.5, 0, 0.5])


def test_montecarlo_checkpoint_members(tmp_path, ckpt):
    doc = _json(run_cli("montecarlo", "policy=checkpoint", f"checkpoint={ckpt}", "grid=eval10",
                        "paths=20", "tau=0.5", "plot=false", f"hydra.run.dir={tmp_path}",
                        "--json"))
    assert len(doc["members"]) == 2


def test_montecarlo_rejects_other_system(tmp_path, ckpt):
    p = invoke_cli("montecarlo", "policy=checkpoint", f"checkpoint={ckpt}", "system.sigma=0.5",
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
    p = invoke_cli("montecarlo", *args, f"hydra.run.dir={tmp_path / 'r'}")
    assert p.returncode == 2 and needle in p.stderr, p.stderr
    assert len(p.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "r").exists()


def test_solve_json(tmp_path):
    doc = _json(run_cli("solve", "tau=0.3", "resolution=[121,81]", "cache=false",
                        f"hydra.run.dir={tmp_path}", "--json"))
    assert 0 < doc["mean_eval10"] <= 1 and 0 < doc["mean_paper100"] <= doc["mean_eval10"]
    assert doc["problem"] == "safety" and doc["sets"]["eval10"]["mean"] == doc["mean_eval10"]
    assert np.asarray(doc["sets"]["paper100"]["values"]).shape == (100, 100)  # axis order
    with h5py.File(tmp_path / "solution.h5") as f:
        assert f["V"].shape[0] == 4  # V_0 .. V_3
    assert (tmp_path / "solution.png").exists()


def test_solve_json_1d_with_convergence(tmp_path):
    doc = _json(run_cli("solve", "system=interval", "tau=0.5", "convergence=true",
                        "mc_paths=400", "cache=false", f"hydra.run.dir={tmp_path}", "--json"))
    for name in ("grid19", "grid99", "sample200"):
        assert 0 < doc[f"mean_{name}"] <= 1, name
    g = doc["sets"]["grid99"]
    assert len(g["axes"][0]) == 99 and len(g["values"]) == 99
    cf = doc["closed_form"]  # continuous time: below the chain's value (discrete monitoring)
    assert cf["set"] == "grid99" and 0 < cf["mean_diff"] < 0.2
    conv = doc["convergence"]
    assert {"half_spacing", "fine_quadrature"} <= set(conv) and "wide_box" not in conv
    assert conv["half_spacing"]["max_abs_change"] < 1e-3
    # the system's evaluation sets and the states near its boundaries (issue 19): interval's
    # boundary is its two faces
    assert set(conv["sets"]) == {"grid19", "grid99", "sample200", "near_dC_faces"}
    checks = doc["mc_cross_check"]
    assert len(checks["points"]) == 6 and checks["max_abs_z"] < 5
    assert doc["figures"] == [str(tmp_path / "solution.png")]


def test_solve_json_3d_periodic_reach_avoid(tmp_path):
    doc = _json(run_cli("solve", "system=dubins_reach", "tau=0.3", "resolution=[21,21,16]",
                        "cache=false", f"hydra.run.dir={tmp_path}", "--json"))
    st = doc["settings"]
    assert doc["problem"] == "reach_avoid" and st["periodic"] == [2] and "curved" in st
    assert st["box"][2] == [-np.pi, np.pi]
    for name in ("slice_psi0", "slice_psi90", "slice_psi0_fine", "sample1000"):
        assert 0 <= doc[f"mean_{name}"] < 1, name
    assert np.asarray(doc["sets"]["slice_psi0"]["values"]).shape == (21, 21)
    assert doc["sets"]["slice_psi0"]["fixed"] == {"2": 0.0}
    assert doc["figures"] == [str(tmp_path / "solution.png")]  # a slice (the policy set is a
    with h5py.File(tmp_path / "solution.h5") as f:  # sample)
        assert f["V"].shape == (4, 21, 21, 16)


def test_solve_refuses_four_dimensions(tmp_path):
    p = invoke_cli("solve", "system=cartpole", f"hydra.run.dir={tmp_path / 'r'}")
    assert p.returncode == 2 and "pirl montecarlo" in p.stderr, p.stderr
    assert len(p.stderr.strip().splitlines()) == 1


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
        c, e = np.asarray(m["critic_grid"]["values"]), np.asarray(m["exact_grid"]["values"])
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
        p = invoke_cli("evaluate", str(ckpt), arg)
        assert p.returncode == 2 and needle in p.stderr, p.stderr
