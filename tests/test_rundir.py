"""Issue 22 item 1: run directories never mix two runs; derived files name their checkpoint."""

from __future__ import annotations

import json
import os
import signal

import numpy as np
import pytest
from conftest import make_cfg, run_cli

from pirl_cli.errors import ConfigError
from pirl_cli.jobs import rundir


def _one_line(stderr: str) -> str:
    lines = [ln for ln in stderr.strip().splitlines() if ln.strip()]
    assert len(lines) == 1, stderr
    return lines[0]


def test_retraining_into_a_run_directory_is_refused_and_overwrite_replaces_it(tmp_path):
    run = tmp_path / "runs" / "ow"
    base = ("train", "episodes=2", "tau=0.5", "tau_D=0.5", "progress=false",
            f"hydra.run.dir={run}")
    p = run_cli(*base, "--json")
    assert p.returncode == 0, p.stderr
    first = (run / "checkpoint.h5").read_bytes()
    (run / "evaluation.h5").write_bytes(b"an old evaluation")  # a derived file of that run
    (run / "calibration.png").write_bytes(b"an old figure")
    # the same directory again: refused in one line, before Hydra touches it
    hydra_cfg = (run / ".hydra" / "config.yaml").read_text()
    p = run_cli(*base[:-1], "seed=5", f"hydra.run.dir={run}")
    assert p.returncode == 2
    msg = _one_line(p.stderr)
    assert "holds another run's files" in msg and "overwrite=true" in msg
    assert f"resume={run / 'checkpoint.h5'}" in msg
    assert (run / ".hydra" / "config.yaml").read_text() == hydra_cfg  # untouched
    assert (run / "checkpoint.h5").read_bytes() == first
    # overwrite=true: the old results go, evaluation files included
    p = run_cli(*base[:-1], "seed=5", "overwrite=true", f"hydra.run.dir={run}", "--json")
    assert p.returncode == 0, p.stderr
    assert json.loads(p.stdout)["seeds"] == [5]
    assert not (run / "evaluation.h5").exists() and not (run / "calibration.png").exists()
    assert (run / "checkpoint.h5").read_bytes() != first
    # a sweep into a sweep directory holding runs: refused before anything runs
    sweep = tmp_path / "sweep"
    (sweep / "0").mkdir(parents=True)
    (sweep / "0" / "metrics.h5").write_bytes(b"x")
    p = run_cli("train", "-m", "seed=0,1", "episodes=1", f"hydra.sweep.dir={sweep}")
    assert p.returncode == 2 and "holds earlier runs" in _one_line(p.stderr)
    assert sorted(q.name for q in sweep.iterdir()) == ["0"]


def test_a_job_refused_after_launch_leaves_no_directory(tmp_path):
    """control_levels with policy=nominal is refused inside the job (after Hydra made the
    directory): the directory goes, and its date folder with it when empty."""
    out = tmp_path / "outputs" / "2026-01-01" / "10-00-00"
    p = run_cli("montecarlo", "policy=nominal", "control_levels=3", "paths=1",
                f"hydra.run.dir={out}")
    assert p.returncode == 2 and "control_levels" in p.stderr
    assert not out.exists() and not out.parent.exists()
    assert (tmp_path / "outputs").exists()  # not above the date folder
    out.mkdir(parents=True)  # a directory that was there before is kept
    p = run_cli("montecarlo", "policy=nominal", "control_levels=3", "paths=1",
                f"hydra.run.dir={out}")
    assert p.returncode == 2 and out.is_dir()


def test_check_fresh_and_discard_in_the_job(tmp_path, monkeypatch):
    """The task's own check (every launcher): refused, in-place resume allowed, overwrite
    removes; discard_if_unused only removes what holds nothing but Hydra's files, and only a
    directory the launch created."""
    monkeypatch.setenv("PIRL_NEW_RUN_DIRS", "1")
    d = tmp_path / "run"
    (d / ".hydra").mkdir(parents=True)
    (d / "train.log").write_text("")
    assert rundir.check_fresh(d) == []  # Hydra's own files are not a run
    (d / "checkpoint.h5").write_bytes(b"c")
    (d / "events.out.tfevents.1.host").write_bytes(b"e")
    with pytest.raises(ConfigError, match="holds another run's files"):
        rundir.check_fresh(d)
    assert rundir.check_fresh(d, resume=str(d / "checkpoint.h5")) == []  # continued in place
    with pytest.raises(ConfigError):
        rundir.check_fresh(d, resume=str(tmp_path / "elsewhere" / "checkpoint.h5"))
    assert not rundir.discard_if_unused(d) and d.exists()
    removed = rundir.check_fresh(d, overwrite=True)
    assert {p.name for p in removed} == {"checkpoint.h5", "events.out.tfevents.1.host"}
    monkeypatch.setenv("PIRL_NEW_RUN_DIRS", "0")  # a directory that existed before the launch
    assert not rundir.discard_if_unused(d) and d.exists()
    monkeypatch.setenv("PIRL_NEW_RUN_DIRS", "1")
    assert rundir.discard_if_unused(d) and not d.exists()


def test_the_training_task_refuses_too(tmp_path, monkeypatch):
    """The check inside the job (what a launcher's worker runs), past the CLI's preflight."""
    from pirl_cli.jobs import tasks

    run = tmp_path / "run"
    run.mkdir()
    (run / "metrics.h5").write_bytes(b"another run's")
    monkeypatch.setattr(tasks, "prevalidate", lambda *a, **k: None)
    (doc,) = tasks.run_task("train", ["episodes=1", "tau=0.5", "tau_D=0.5",
                                      "progress=false", f"hydra.run.dir={run}"])
    assert "holds another run's files (metrics.h5)" in doc["error"]
    assert (run / "metrics.h5").read_bytes() == b"another run's"
    assert not (run / "checkpoint.h5").exists()


def test_an_interrupted_run_says_how_to_resume(tmp_path, capsys):
    from pirl_cli.jobs.train import train

    cfg = make_cfg("episodes=50", "tau=0.5", "tau_D=0.5", "progress=false")

    def interrupt(trainer):
        if int(trainer.episodes_done.min()) == 3:
            os.kill(os.getpid(), signal.SIGINT)  # train()'s handler: save and stop

    res = train(cfg, tmp_path, on_progress=interrupt)
    assert res["interrupted"] and res["episodes"] < 50
    err = capsys.readouterr().err
    assert f"pirl train resume={tmp_path / 'checkpoint.h5'} hydra.run.dir={tmp_path}" in err
    assert res["resume_command"] in err


def test_compare_leaves_out_stale_evaluations(tmp_path, capsys):
    """An evaluation.h5 whose checkpoint_sha256 is not the run's checkpoint's (retrained), or
    that has none, is left out of the statistics and counted as stale."""
    from pirl_cli.config import resolved_yaml
    from pirl_cli.jobs.checkpoint import save_metrics
    from pirl_cli.reports.compare import compare
    from pirl_cli.storage import atomic_h5, stamp

    cfg = make_cfg("num_seeds=1")
    mse = {"fresh": 0.1, "retrained": 0.9, "unmarked": 0.7}
    for name, value in mse.items():
        run = tmp_path / "runs" / name
        save_metrics(run / "metrics.h5", [[(1.0, 1.0, 3, 0.5, 0.1, 0.0, 0.0, 0.1, 1)] * 4],
                     seeds=[0], config_yaml=resolved_yaml(cfg))
        (run / "checkpoint.h5").write_bytes(name.encode())
        with atomic_h5(run / "evaluation.h5") as f:
            stamp(f, "pirl-evaluation", "{}")
            if name == "fresh":
                f.attrs["checkpoint_sha256"] = rundir.file_sha256(run / "checkpoint.h5")
            elif name == "retrained":
                f.attrs["checkpoint_sha256"] = rundir.file_sha256(run / "metrics.h5")
            f["summary/mse_critic_vs_exact"] = np.asarray([value])
    res = compare([str(tmp_path / "runs")], out=str(tmp_path / "cmp"), window=2,
                  progress=True)
    err = capsys.readouterr().err
    assert "compare: 3/3 runs (100%)" in err and "ETA" in err  # its progress (item 2)
    assert err.count("left out") == 2 and "rerun pirl evaluate" in err
    (g,) = res["groups"]
    assert g["stale"] == 2 and g["seeds"] == 3
    assert g["mse_critic_vs_exact"]["n"] == 1 and g["mse_critic_vs_exact"]["mean"] == 0.1
    md = (tmp_path / "cmp" / "comparison.md").read_text()
    assert md.startswith("| group | seeds | stale |")
