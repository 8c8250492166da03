"""End-to-end smoke tests of the CLI in subprocesses (tiny budgets)."""

from __future__ import annotations

import json

import h5py
import numpy as np
import pytest
import torch
from conftest import invoke_cli, run_cli

from pirl_cli.jobs.critic import Critic
from pirl_cli.jobs.train import METRIC_COLUMNS


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    run = tmp_path_factory.mktemp("run") / "r"
    p = run_cli("train", "episodes=30", "tau_D=1.0", "seed=0", f"hydra.run.dir={run}",
                "--json")
    assert p.returncode == 0, p.stderr
    return run, json.loads(p.stdout)


def test_train_writes_documented_files(trained):
    run, doc = trained
    for key in ("run_dir", "checkpoint", "episodes", "updates", "wall_s", "final"):
        assert key in doc
    assert doc["episodes"] == 30 and doc["updates"] > 0
    assert (run / ".hydra" / "config.yaml").exists()
    with h5py.File(run / "checkpoint.h5", "r") as f:
        assert f.attrs["format"] == "pirl-checkpoint"
        assert int(f.attrs["format_version"]) == 2
        assert "tau_D: 1.0" in f.attrs["config"]
        assert "lam: 0.01" in f.attrs["config"]  # the tuned default's lambda (filled in)
        assert f["weights/layer0/W"].shape == (1, 3, 32)
        assert f["weights/layer3/W"].shape == (1, 32, 5)
        for grp in ("target", "optim", "replay", "rng", "env", "counters"):
            assert grp in f
        assert int(f["episodes"][0]) == 30
    with h5py.File(run / "metrics.h5", "r") as f:
        assert f.attrs["format"] == "pirl-metrics"
        for col in METRIC_COLUMNS:
            assert f[f"episodes/{col}"].shape == (1, 30)
        safe = f["episodes/safe"][()]
        ret = f["episodes/return"][()]
        assert np.array_equal(safe, ret)  # sparse reward: return 1 iff safe
        assert f["episodes/length"][()].max() <= 11


def test_evaluate_json_grid_convention(trained):
    """Every grid is {"axes": [...], "values": nested}: values[i][j] at (axes[0][i], axes[1][j])."""
    run, _ = trained
    p = run_cli("evaluate", str(run / "checkpoint.h5"), "--json")
    assert p.returncode == 0, p.stderr
    doc = json.loads(p.stdout)
    assert doc["tau"] == 2.0 and doc["critic_set"]["name"] == "eval10"
    grid = doc["critic_grid"]
    x1, x2 = grid["axes"]
    assert len(x1) == 10 and len(x2) == 10 and x1[0] == -1.2 and x2[-1] == 0.9
    values = np.asarray(grid["values"])
    assert values.shape == (10, 10)
    critic = Critic.load(run / "checkpoint.h5")
    i, j = 2, 7
    x = torch.tensor([[x1[i], x2[j]]])
    assert abs(float(critic.value(2.0, x)[0, 0]) - values[i][j]) < 1e-6
    assert np.asarray(doc["exact_grid"]["values"]).shape == (10, 10)
    assert "policy_mc_mean_paper100" in doc and "optimality_gap_paper100" in doc
    assert (run / "evaluation.h5").exists()
    with h5py.File(run / "evaluation.h5") as f:
        np.testing.assert_allclose(f["critic_grid"][0], values, rtol=0, atol=1e-12)
        assert f.attrs["critic_set"] == "eval10" and f.attrs["policy_set"] == "paper100"


def test_evaluate_prints_table(trained):
    run, _ = trained
    p = run_cli("evaluate", str(run / "checkpoint.h5"))
    assert p.returncode == 0, p.stderr
    assert "critic mean" in p.stdout


def test_multirun_gives_two_run_dirs(tmp_path):
    sweep = tmp_path / "sweep"
    p = run_cli("train", "-m", "seed=0,1", "episodes=3", "tau_D=0.5",
                f"hydra.sweep.dir={sweep}", "--json")
    assert p.returncode == 0, p.stderr
    doc = json.loads(p.stdout)
    assert len(doc["runs"]) == 2
    for n in ("0", "1"):
        assert (sweep / n / "checkpoint.h5").exists()
        assert (sweep / n / ".hydra" / "overrides.yaml").exists()


@pytest.mark.parametrize("args", [["--cfg", "job", "tau_D=1.5"], ["tau_D=1.5", "--cfg", "job"]])
def test_cfg_job_prints_config(args):
    p = run_cli("train", *args)  # flags before or after overrides
    assert p.returncode == 0, p.stderr
    assert "tau_D: 1.5" in p.stdout


def test_hydra_argv_puts_flags_first():
    from pirl_cli.jobs.tasks import hydra_argv

    assert hydra_argv(["a=1", "--cfg", "job", "-m", "b=2"], ["x=1"]) == [
        "--cfg", "job", "-m", "a=1", "b=2", "x=1"]
    assert hydra_argv(["a=1", "--info", "c=3"], ["x=1"]) == ["a=1", "c=3", "x=1", "--info"]
    assert hydra_argv(["--info", "defaults", "a=1"], []) == ["--info", "defaults", "a=1"]


@pytest.mark.parametrize("args, needle", [
    (["system=nope"], "unknown system 'nope'"),
    (["tau=-1"], "tau=-1.0 is invalid"),
    (["tau_D=3.0"], "tau_D=3.0 is invalid"),
    (["episodes=0"], "episodes=0 is invalid"),
    (["episodes=abc"], "episodes=abc"),
    (["lam=-1"], "lam=-1.0 is invalid"),
    (["tau=2.05"], "not a whole number of steps"),
    (["tau_D=1.05"], "not a whole number of steps"),
    (["-m", "seed=0,1", "algorithm=dqn,bogus"], "unknown algorithm 'bogus'"),
    (["hydra/launcher=nope"], "unknown hydra/launcher 'nope'"),
])
def test_bad_input_is_one_line_exit_2(tmp_path, args, needle):
    p = run_cli("train", *args, f"hydra.run.dir={tmp_path / 'r'}",
                f"hydra.sweep.dir={tmp_path / 's'}")
    assert p.returncode == 2
    err = p.stderr.strip()
    assert needle in err
    assert len(err.splitlines()) == 1 and "Traceback" not in err
    assert not (tmp_path / "r").exists() and not (tmp_path / "s").exists()


def test_evaluate_bad_files(tmp_path):
    junk = tmp_path / "junk.h5"
    junk.write_bytes(b"not hdf5 at all")
    other = tmp_path / "other.h5"
    with h5py.File(other, "w") as f:
        f["x"] = 1
    for path, needle in [(tmp_path / "missing.h5", "no such file"),
                         (junk, "not an HDF5 file"), (other, "not a pirl-checkpoint")]:
        p = invoke_cli("evaluate", str(path))
        assert p.returncode == 2
        assert needle in p.stderr and len(p.stderr.strip().splitlines()) == 1


def test_help_describes_every_command():
    p = run_cli("--help")
    assert p.returncode == 0
    for cmd in ("train", "evaluate", "montecarlo", "solve", "compare"):
        assert cmd in p.stdout
    p = run_cli("train", "--help")
    assert p.returncode == 0 and "OVERRIDES" in p.stdout


@pytest.mark.parametrize("version", [0, 3])
def test_evaluate_rejects_other_format_versions(trained, tmp_path, version):
    import shutil

    run, _ = trained
    ckpt = tmp_path / "checkpoint.h5"
    shutil.copy(run / "checkpoint.h5", ckpt)
    with h5py.File(ckpt, "r+") as f:
        f.attrs["format_version"] = version
    p = run_cli("evaluate", str(ckpt))
    assert p.returncode == 2
    assert f"format version {version}" in p.stderr and "reads version 1 or 2" in p.stderr
    assert not (tmp_path / "evaluation.h5").exists()


def test_a_version_1_checkpoint_is_evaluated_but_not_resumed(trained, tmp_path):
    import shutil

    run, _ = trained
    ckpt = tmp_path / "checkpoint.h5"
    shutil.copy(run / "checkpoint.h5", ckpt)
    with h5py.File(ckpt, "r+") as f:
        f.attrs["format_version"] = 1
    p = run_cli("evaluate", str(ckpt), "mc=false", "exact=false", "--json")
    assert p.returncode == 0, p.stderr
    p = run_cli("train", f"resume={ckpt}", "episodes=40", f"hydra.run.dir={tmp_path / 'r'}")
    assert p.returncode == 2
    assert "format version 1" in p.stderr and "not resumed" in p.stderr
    assert len(p.stderr.strip().splitlines()) == 1
