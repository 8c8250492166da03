"""`pirl compare` groups runs by the settings that differ and aggregates over seeds."""

from __future__ import annotations

import json

import numpy as np
from conftest import invoke_cli, make_cfg, run_cli

from pirl_cli.jobs.train import train
from pirl_cli.reports.compare import moving_mean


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
    p = invoke_cli("compare", str(tmp_path / "nope"))
    assert p.returncode == 2 and len(p.stderr.strip().splitlines()) == 1


def test_mean_std_median_over_seeds_on_synthetic_runs(tmp_path):
    """Runs with known records and evaluation metrics: compare's statistics are the sample mean,
    the sample standard deviation (ddof = 1) and the median over every member of a group, and the
    ensemble row is over the group's runs."""
    import h5py

    from pirl_cli.config import resolved_yaml
    from pirl_cli.jobs.checkpoint import save_metrics
    from pirl_cli.jobs.rundir import file_sha256
    from pirl_cli.storage import atomic_h5, stamp

    # group A: two runs of 2 members; unsafe episodes per member 1, 3 | 0, 4
    unsafe = {"a0": [1, 3], "a1": [0, 4]}
    mse = {"a0": [0.1, 0.2], "a1": [0.3, 0.6]}
    ens = {"a0": 0.05, "a1": 0.15}
    for name in ("a0", "a1"):
        cfg = make_cfg("seed=0" if name == "a0" else "seed=2", "num_seeds=2")
        records = []
        for u in unsafe[name]:
            safe = [0.0] * u + [1.0] * (6 - u)
            records.append([(s, s, 3, 0.5, 0.1, 0.0, 0.0, 0.1, 1) for s in safe])
        run = tmp_path / "runs" / name
        save_metrics(run / "metrics.h5", records, seeds=[0, 1],
                     config_yaml=resolved_yaml(cfg))
        (run / "checkpoint.h5").write_bytes(name.encode())  # what the evaluation is of
        with atomic_h5(run / "evaluation.h5") as f:
            stamp(f, "pirl-evaluation", "{}")
            f.attrs["checkpoint_sha256"] = file_sha256(run / "checkpoint.h5")
            f["summary/mse_critic_vs_exact"] = np.asarray(mse[name])
            f["ensemble/summary/mse_critic_vs_exact"] = ens[name]
        with h5py.File(run / "metrics.h5") as f:
            assert f["counts"][()].tolist() == [6, 6]
    out = tmp_path / "cmp"
    p = run_cli("compare", str(tmp_path / "runs"), f"out={out}", "window=2", "--json")
    assert p.returncode == 0, p.stderr
    (g,) = json.loads(p.stdout)["groups"]
    u = np.array([1, 3, 0, 4], dtype=float)
    m = np.array([0.1, 0.2, 0.3, 0.6])
    assert g["seeds"] == 4 and g["stale"] == 0
    assert g["unsafe_episodes"]["mean"] == 2.0
    assert np.isclose(g["unsafe_episodes"]["std"], u.std(ddof=1))  # sqrt(10/3), not sqrt(10/4)
    assert g["unsafe_episodes"]["median"] == 2.0
    assert np.isclose(g["mse_critic_vs_exact"]["mean"], m.mean())
    assert np.isclose(g["mse_critic_vs_exact"]["std"], m.std(ddof=1))
    assert np.isclose(g["mse_critic_vs_exact"]["median"], 0.25)
    e = g["ensemble"]["mse_critic_vs_exact"]
    assert e["n"] == 2 and np.isclose(e["mean"], 0.1) and np.isclose(e["std"], np.std([0.05, 0.15],
                                                                                        ddof=1))
    md = (out / "comparison.md").read_text()
    assert "[ensemble]" in md and "median 0.25" in md
