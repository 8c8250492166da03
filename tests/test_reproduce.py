"""`pirl reproduce`: its tables from known numbers, and (slow) the quick end-to-end run."""

from __future__ import annotations

import json
from pathlib import Path

import h5py
import numpy as np
import pytest
from conftest import invoke_cli, run_cli

from pirl_cli.reports.reproduce import Settings, sweep_overrides, targets
from pirl_cli.reports.reproduce_report import fig4_table, per_seed_table


def _row(algo="pirl", tau_D=1.0, gaps=(0.001, 0.003, 0.0005), ens_gap=0.0008):
    return {"algorithm": algo, "tau_D": tau_D, "lam": 0.01, "seeds": [1000, 1001, 1002],
            "mse_critic_vs_mc": [0.002, 0.004, 0.003], "mse_critic_vs_exact": [0.001, 0.005,
                                                                               0.002],
            "gap": list(gaps), "unsafe": [10.0, 12.0, 14.0], "wall_s": 5.0,
            "ensemble": {"mse_critic_vs_mc": 0.0025, "mse_critic_vs_exact": 0.0015,
                         "gap": ens_gap}}


def test_fig4_table_has_mean_std_median_and_the_ensemble():
    lines = fig4_table([_row()])
    seeds, ens = lines[2], lines[3]
    # mean 0.003, std (ddof = 1) 0.001, median 0.003 of the MSE critic vs MC
    assert "| seeds | 0.003 ± 0.001 (median 0.003) |" in seeds
    assert "0.002667 ± 0.0021 (median 0.002)" in seeds  # critic vs exact: std of 1, 5, 2 e-3
    assert "| ensemble | 0.0025 | 0.0015 | 0.0008 |" in ens
    per_seed = per_seed_table([_row()])
    assert "seed 1000 | seed 1001 | seed 1002" in per_seed[0]
    assert "+0.0010 | +0.0030 | +0.0005" in "".join(per_seed)


def test_targets_grade_every_seed_and_the_ensemble():
    rows = [_row(tau_D=t) for t in (1.0, 1.5, 2.0)] + [_row("pirl_boundary", t)
                                                       for t in (1.0, 1.5, 2.0)]
    rows[1]["gap"] = [0.001, 0.0015, 0.0019]
    fig3 = {"pirl": {500: [0.7, 0.7]}, "dqn": {500: [0.6, 0.6]}}
    t = {x["target"]: x for x in targets(rows, fig3, Settings(out=None, snapshots=(500,)))}
    assert not t["every seed's policy within 0.002 of Psi* on 100x100 (tau_D=1.0)"]["met"]
    assert t["every seed's policy within 0.002 of Psi* on 100x100 (tau_D=1.5)"]["met"]
    assert t["ensemble policy within 0.002 of Psi* on 100x100 (tau_D=1.0)"]["met"]
    below = t["ensemble critic's MSE vs exact below the average member's (tau_D=1.0)"]
    assert below["met"] and np.isclose(below["value"], 0.0015 - 0.008 / 3)


def test_sweeps_use_the_held_out_seeds_and_pass_overrides_and_launchers():
    s = Settings(out=Path("out"), extra=("system.sigma=0.25",))
    cmd = sweep_overrides("fig4", s)
    assert "seed=1000" in cmd and "system.sigma=0.25" in cmd and "hydra.launcher.n_jobs=2" in cmd
    s.launcher = "submitit_local"
    cmd = sweep_overrides("fig4", s)
    assert "hydra/launcher=submitit_local" in cmd and not any("n_jobs" in c for c in cmd)


def test_reproduce_rejects_a_bad_override_before_training(tmp_path):
    p = invoke_cli("reproduce", "quick=true", f"out={tmp_path}", "nonsense_key=3")
    assert p.returncode == 2 and "nonsense_key" in p.stderr
    assert len(p.stderr.strip().splitlines()) == 1 and not (tmp_path / "runs").exists()


@pytest.mark.slow
def test_reproduce_quick_end_to_end(tmp_path):
    """The quick reproduction on a changed system: every figure, the report with its
    ensemble rows, and the system and horizon taken from the runs."""
    p = run_cli("reproduce", "quick=true", f"out={tmp_path}", "system.sigma=0.25", "--json",
                timeout=1800)
    assert p.returncode == 0, p.stderr
    doc = json.loads(p.stdout)
    report = (tmp_path / "REPORT.md").read_text()
    for head in ("## Targets", "| ensemble |", "### Per seed", "seeds 1000-1001",
                 "ensemble policy within 0.002"):
        assert head in report, head
    assert len(doc["figures"]) == 5 and all((tmp_path / f).exists() for f in doc["figures"])
    with h5py.File(tmp_path / "reproduction.h5") as f:
        assert f["fig4/pirl_tauD1.0/seeds"][()].tolist() == [1000, 1001]
    cfg = (tmp_path / "runs" / "fig4" / "0" / ".hydra" / "config.yaml").read_text()
    assert "sigma: 0.25" in cfg
