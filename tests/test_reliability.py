"""Crash safety, exact resume, non-finite losses, signals and fuzzed input (issue: reliability)."""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import h5py
import numpy as np
import pytest
from conftest import REPO, make_cfg
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from typer.testing import CliRunner

from pirl_cli.cli import app
from pirl_cli.jobs.critic import Critic
from pirl_cli.jobs.train import NonFiniteLoss, train


def _table(path):
    with h5py.File(path, "r") as f:
        return {k: f["episodes"][k][()] for k in f["episodes"]}


def test_resume_gives_the_same_numbers(tmp_path):
    base = ("progress=false", "tau_D=0.5", "seed=7", "checkpoint_every=1000")
    train(make_cfg(*base, "episodes=40"), tmp_path / "straight")
    train(make_cfg(*base, "episodes=20"), tmp_path / "first")
    ckpt = tmp_path / "first" / "checkpoint.h5"
    overrides = [f"resume={ckpt}", "episodes=40"]
    train(make_cfg(*overrides), tmp_path / "resumed", overrides=overrides)
    a, b = _table(tmp_path / "straight" / "metrics.h5"), _table(tmp_path / "resumed" / "metrics.h5")
    assert a["return"].shape == (1, 40)
    for k in a:
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)
    with h5py.File(tmp_path / "straight" / "checkpoint.h5") as f1, \
            h5py.File(tmp_path / "resumed" / "checkpoint.h5") as f2:
        np.testing.assert_array_equal(f1["weights/layer1/W"][()], f2["weights/layer1/W"][()])
        np.testing.assert_array_equal(f1["target/theta"][()], f2["target/theta"][()])


def test_resume_from_a_snapshot_with_lr_schedule(tmp_path):
    """With a fast cosine schedule, resuming a 40-episode run from its snapshot after 20
    episodes continues it exactly."""
    base = ("progress=false", "tau_D=0.5", "seed=3", "algorithm.lr_final=1e-5",
            "algorithm.lr_decay_episodes=30", "episodes=40")
    train(make_cfg(*base, "snapshots=[20]"), tmp_path / "straight")
    ov = [f"resume={tmp_path / 'straight' / 'checkpoint_ep20.h5'}", "episodes=40"]
    train(make_cfg(*ov), tmp_path / "resumed", overrides=ov)
    a, b = _table(tmp_path / "straight" / "metrics.h5"), _table(tmp_path / "resumed" / "metrics.h5")
    for k in a:
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)


def test_resume_rejects_a_changed_setting(tmp_path):
    from pirl_cli.config import ConfigError

    train(make_cfg("progress=false", "tau_D=0.5", "episodes=3"), tmp_path / "a")
    ov = [f"resume={tmp_path / 'a' / 'checkpoint.h5'}", "tau_D=1.0", "episodes=6"]
    with pytest.raises(ConfigError, match="tau_D"):
        train(make_cfg(*ov), tmp_path / "b", overrides=ov)


@pytest.mark.parametrize("num_seeds", [1, 2])
def test_non_finite_loss_leaves_the_last_good_checkpoint(tmp_path, num_seeds):
    """mu = 1e39 overflows float32: the weighted loss becomes inf, then the weights NaN. With a
    checkpoint after every episode, the run stops with a message naming the term, the episode
    and the member, and the checkpoint on disk is the last good one: finite weights, target
    network and optimiser state, from before the failing episode."""
    cfg = make_cfg("progress=false", "episodes=200", "mu=1e39", "tau_D=0.5",
                   "checkpoint_every=1", f"num_seeds={num_seeds}")
    with pytest.raises(NonFiniteLoss) as info:
        train(cfg, tmp_path / "nan")
    msg = str(info.value)
    m = re.search(r"loss term '(\w+)' became non-finite in episode (\d+) of member (\d+) "
                  r"\(seed (\d+)\)", msg)
    assert m, msg
    episode, member, seed = int(m.group(2)), int(m.group(3)), int(m.group(4))
    assert seed == member  # seed=0: member k has seed k
    with h5py.File(tmp_path / "nan" / "checkpoint.h5", "r") as f:
        for name in ("weights/layer0/W", "weights/layer3/W", "target/theta", "optim/m",
                     "optim/v", "counters/ep_loss"):
            assert np.all(np.isfinite(f[name][()])), name
        assert int(f["episodes"][member]) < episode
    Critic.load(tmp_path / "nan" / "checkpoint.h5")


def test_non_finite_loss_before_the_first_checkpoint_writes_none(tmp_path):
    cfg = make_cfg("progress=false", "episodes=200", "mu=1e39", "tau_D=0.5")
    with pytest.raises(NonFiniteLoss, match="member 0"):
        train(cfg, tmp_path / "nan")
    assert not (tmp_path / "nan" / "checkpoint.h5").exists()


def _start(tmp_path, *extra):
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    return subprocess.Popen(
        [sys.executable, "-m", "pirl_cli", "train", "episodes=100000", "tau_D=0.5",
         "checkpoint_every=5", f"hydra.run.dir={tmp_path / 'run'}", *extra],
        cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)


def _wait_for(path, proc, timeout=120):
    t0 = time.monotonic()
    while not path.exists():
        assert proc.poll() is None, proc.communicate()
        assert time.monotonic() - t0 < timeout
        time.sleep(0.2)


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_signal_saves_a_final_checkpoint(tmp_path, sig):
    proc = _start(tmp_path)
    ckpt = tmp_path / "run" / "checkpoint.h5"
    try:
        _wait_for(ckpt, proc)
        proc.send_signal(sig)
        out, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 0, err
    assert "checkpoint saved to" in err and str(ckpt) in err
    c = Critic.load(ckpt)
    assert 5 <= int(c.episodes[0]) < 100000


@pytest.mark.slow
def test_kill_9_leaves_the_previous_checkpoint_readable(tmp_path):
    ckpt = tmp_path / "run" / "checkpoint.h5"
    for delay in (0.3, 0.9, 1.7, 2.6):
        # overwrite=true: each round starts over in the run directory the last one was killed in
        proc = _start(tmp_path, "checkpoint_every=1", "overwrite=true")
        try:
            _wait_for(ckpt, proc)
            time.sleep(delay)
        finally:
            proc.kill()  # also when the wait failed: no training process outlives the test
            proc.communicate()
        Critic.load(ckpt)
        leftovers = [p.name for p in (tmp_path / "run").iterdir() if p.name.endswith(".tmp")]
        # a temporary file may be left by the kill, never a half-written checkpoint.h5
        assert all(n.startswith(".checkpoint.h5.") or n.startswith(".metrics.h5.")
                   for n in leftovers)
        ckpt.unlink()


# --- fuzzing -------------------------------------------------------------------------------
# Derandomized by default so CI sees the same inputs every run; PIRL_FUZZ_RANDOM=1
# PIRL_FUZZ_EXAMPLES=300 explores new ones (300 + 300 passed when this was written).
runner = CliRunner()
FIXTURE_OK = [HealthCheck.function_scoped_fixture]  # tmp_path is reused across examples
KEYS = ["system", "network", "algorithm", "lam", "mu", "seed", "device", "dtype", "threads",
        "progress", "algorithm.lr", "algorithm.eta", "network.hidden", "algorithm.reward",
        "system.dt", "system.sigma", "checkpoint_every", "resume", "nonsense", "+extra"]
value = st.one_of(st.text(alphabet=st.characters(codec="ascii", exclude_characters="\x00"),
                          max_size=8),
                  st.integers(-5, 5).map(str), st.floats(-1e3, 1e3).map(repr),
                  st.sampled_from(["null", "[1,2]", "beard", "dqn", "-1", "1e400", "nan"]))
override = st.one_of(st.builds(lambda k, v: f"{k}={v}", st.sampled_from(KEYS), value),
                     st.text(max_size=10))


def _check(result, tmp_path, hydra_dirs):
    assert result.exit_code in (0, 2), (result.output, result.exception)
    assert result.exception is None or isinstance(result.exception, SystemExit)
    assert "Traceback" not in result.output
    if result.exit_code == 2:
        assert len(result.stderr.strip().splitlines()) == 1
    stray = [p for p in tmp_path.rglob("*") if p.is_file()
             and not any(str(p).startswith(str(d)) for d in hydra_dirs)]
    assert not stray, stray


@settings(max_examples=int(os.environ.get("PIRL_FUZZ_EXAMPLES", 40)), deadline=None,
          suppress_health_check=FIXTURE_OK, derandomize=not os.environ.get("PIRL_FUZZ_RANDOM"))
@given(ovs=st.lists(override, max_size=3))
def test_fuzz_train_overrides(tmp_path, ovs):
    run = tmp_path / "run"
    # overwrite=true: every example trains into the same directory (a valid example after the
    # first would otherwise be refused as another run's directory, and check less)
    result = runner.invoke(app, ["train", "episodes=1", "tau=0.2", "tau_D=0.1", "overwrite=true",
                                 f"hydra.run.dir={run}", *ovs])
    _check(result, tmp_path, [run])


@settings(max_examples=int(os.environ.get("PIRL_FUZZ_EXAMPLES", 25)), deadline=None,
          suppress_health_check=FIXTURE_OK, derandomize=not os.environ.get("PIRL_FUZZ_RANDOM"))
@given(blob=st.binary(max_size=2048), hdf5_magic=st.booleans())
def test_fuzz_checkpoint_bytes(tmp_path, blob, hdf5_magic):
    path = tmp_path / "fake.h5"
    path.write_bytes((b"\x89HDF\r\n\x1a\n" if hdf5_magic else b"") + blob)
    result = runner.invoke(app, ["evaluate", str(path)])
    assert result.exit_code == 2
    _check(result, tmp_path, [path])
    result = runner.invoke(app, ["train", f"resume={path}", f"hydra.run.dir={tmp_path / 'r'}"])
    assert result.exit_code == 2
    _check(result, tmp_path, [path])


@pytest.fixture(scope="module")
def valid_checkpoint(tmp_path_factory):
    run = tmp_path_factory.mktemp("valid") / "run"
    train(make_cfg("progress=false", "episodes=6", "tau_D=0.3", "num_seeds=2"), run)
    return run / "checkpoint.h5"


# every part of a checkpoint, and what a mutation does to it
_PARTS = ["weights/layer0/W", "weights/layer3/b", "target/theta", "optim/m", "optim/t",
          "replay/s", "replay/size", "rng/generator", "rng/pos", "env/x", "env/need_reset",
          "counters/epsilon", "counters/steps", "counters/episodes_done", "episodes",
          "metrics/counts", "metrics/episodes/return", "metrics/episodes/length"]
_ATTRS = ["config", "seeds", "format", "format_version"]


def _mutate(path, kind: str, target: str) -> None:
    with h5py.File(path, "r+") as f:
        if kind == "drop_attr":
            del f.attrs[target]
        elif kind == "bad_config":
            f.attrs["config"] = "tau: [unclosed"
        elif kind == "drop":
            del f[target]
        else:  # "reshape": the same name, one more entry along the first axis
            data = f[target][()]
            del f[target]
            f[target] = np.concatenate([data, data[:1]]) if data.ndim else np.asarray([data, data])


@settings(max_examples=int(os.environ.get("PIRL_FUZZ_EXAMPLES", 30)), deadline=None,
          suppress_health_check=FIXTURE_OK, derandomize=not os.environ.get("PIRL_FUZZ_RANDOM"))
@given(mutation=st.one_of(
    st.tuples(st.sampled_from(["drop", "reshape"]), st.sampled_from(_PARTS)),
    st.tuples(st.just("drop_attr"), st.sampled_from(_ATTRS)),
    st.just(("bad_config", "config"))))
def test_fuzz_mutated_checkpoints(tmp_path, valid_checkpoint, mutation):
    """A valid checkpoint with a dataset or attribute dropped or a shape changed: `resume`
    refuses it with one line (exit 2) and no run directory; `evaluate` either refuses it the
    same way or, if what it reads is intact, evaluates it."""
    import shutil
    import tempfile

    tmp_path = Path(tempfile.mkdtemp(dir=tmp_path))  # hypothesis reuses tmp_path: one each
    path = tmp_path / "mutated.h5"
    shutil.copy(valid_checkpoint, path)
    _mutate(path, *mutation)
    run = tmp_path / "r"
    result = runner.invoke(app, ["train", f"resume={path}", "episodes=12",
                                 f"hydra.run.dir={run}"])
    assert result.exit_code == 2, (mutation, result.output)
    _check(result, tmp_path, [path])
    assert not (run / "checkpoint.h5").exists()
    result = runner.invoke(app, ["evaluate", str(path), "mc=false", "exact=false", "--json"])
    assert result.exit_code in (0, 2), (mutation, result.output)
    _check(result, tmp_path, [path, path.with_name("evaluation.h5")])
    if mutation[1].startswith("weights") or mutation[1] in ("config", "format",
                                                              "format_version", "seeds"):
        assert result.exit_code == 2, mutation


def test_td3_non_finite_loss_leaves_the_last_good_checkpoint(tmp_path):
    """The same guard on TD3-PIRL (issue 13): the run stops naming the term and the member, and
    every float array of the checkpoint on disk (critics, actor, targets, both optimisers) is
    finite and from before the failing episode."""
    cfg = make_cfg("algorithm=td3_pirl", "progress=false", "episodes=200", "mu=1e39",
                   "tau_D=0.5", "checkpoint_every=1", "num_seeds=2")
    with pytest.raises(NonFiniteLoss) as info:
        train(cfg, tmp_path / "nan")
    m = re.search(r"became non-finite in episode (\d+) of member (\d+)", str(info.value))
    assert m, str(info.value)
    episode, member = int(m.group(1)), int(m.group(2))
    seen = []
    with h5py.File(tmp_path / "nan" / "checkpoint.h5", "r") as f:
        def check(name, obj):
            # (metrics/ pads the shorter members' records with NaN by design)
            if isinstance(obj, h5py.Dataset) and obj.dtype.kind == "f" and \
                    not name.startswith("metrics/"):
                assert np.all(np.isfinite(obj[()])), name
                seen.append(name)
        f.visititems(check)
        assert int(f["episodes"][member]) < episode
    assert any(n.startswith("actor") for n in seen) and any("optim" in n for n in seen)
    Critic.load(tmp_path / "nan" / "checkpoint.h5")
