"""``pirl merge``: runs of consecutive seeds joined into the checkpoint of the one run that
trains them all (pirl_cli/jobs/merge.py): the same arrays, records and config, so that it
resumes as that run; and the refusals (a gap, an overlap, another config, a used out=DIR)."""

from __future__ import annotations

import h5py
import numpy as np
import pytest
from conftest import make_cfg
from typer.testing import CliRunner

from pirl_cli.cli import app
from pirl_cli.errors import ConfigError
from pirl_cli.jobs.merge import merge_checkpoints
from pirl_cli.jobs.train import train

# past learning_starts, so that weights, Adam, replay and streams all move
BASE = ("progress=false", "checkpoint_every=1000", "algorithm.learning_starts=32",
        "algorithm.eps_decay=1e-2", "algorithm.lr_final=1e-5", "algorithm.lr_decay_episodes=20",
        "episodes=12", "tau_D=1.0")


def _train(path, *overrides):
    ov = list(overrides)
    train(make_cfg(*BASE, *ov), path, overrides=ov)
    return path / "checkpoint.h5"


def _datasets(path) -> dict[str, np.ndarray]:
    out: dict[str, np.ndarray] = {}
    with h5py.File(path, "r") as f:
        f.visititems(lambda name, obj: out.__setitem__(name, obj[()])
                     if isinstance(obj, h5py.Dataset) else None)
        attrs = {k: (v.tolist() if isinstance(v, np.ndarray) else v) for k, v in f.attrs.items()
                 if k != "pirl_version"}
    return out, attrs


def _assert_same_files(a, b) -> None:
    da, aa = _datasets(a)
    db, ab = _datasets(b)
    assert sorted(da) == sorted(db)
    for name in da:
        assert da[name].dtype == db[name].dtype, name
        assert np.array_equal(da[name], db[name], equal_nan=da[name].dtype.kind == "f"), name
    assert aa == ab


@pytest.mark.parametrize("algo", ["pirl", "td3_pirl"])
def test_merged_runs_are_the_run_of_all_members(tmp_path, algo):
    """seed=5 num_seeds=2 and seed=7 num_seeds=1, given out of order, merge into the
    checkpoint and metrics of seed=5 num_seeds=3: every dataset, dtype and header attribute
    (the config YAML included) equal; resumed, the two continue identically."""
    a = f"algorithm={algo}"
    whole = _train(tmp_path / "whole", a, "seed=5", "num_seeds=3")
    first = _train(tmp_path / "first", a, "seed=5", "num_seeds=2")
    last = _train(tmp_path / "last", a, "seed=7", "num_seeds=1")
    res = merge_checkpoints([str(last), str(first)], out=str(tmp_path / "merged"))
    assert res["members"] == 3 and res["seeds"] == [5, 6, 7] and res["episodes"] == [12] * 3
    merged = tmp_path / "merged" / "checkpoint.h5"
    _assert_same_files(merged, whole)
    _assert_same_files(tmp_path / "merged" / "metrics.h5", tmp_path / "whole" / "metrics.h5")
    # the members are different runs (the test compares something that differs per seed)
    d, _ = _datasets(whole)
    assert not np.array_equal(d["target/theta"][0], d["target/theta"][1])
    for name, ckpt in (("r_whole", whole), ("r_merged", merged)):
        ov = [f"resume={ckpt}", "episodes=16"]
        train(make_cfg(*ov), tmp_path / name, overrides=ov)
    _assert_same_files(tmp_path / "r_merged" / "checkpoint.h5",
                       tmp_path / "r_whole" / "checkpoint.h5")


def test_merge_refuses_what_is_not_one_run(tmp_path):
    one = _train(tmp_path / "one", "seed=0", "episodes=3")
    three = _train(tmp_path / "three", "seed=2", "episodes=3")
    other = _train(tmp_path / "other", "seed=1", "episodes=3", "lam=0.02")
    twin = _train(tmp_path / "twin", "seed=0", "num_seeds=2", "episodes=3")
    with pytest.raises(ConfigError, match=r"seeds 1 are missing between"):
        merge_checkpoints([str(one), str(three)], out=str(tmp_path / "m"))
    with pytest.raises(ConfigError, match=r"overlap"):
        merge_checkpoints([str(one), str(twin)], out=str(tmp_path / "m"))
    with pytest.raises(ConfigError, match=r"not a run of .* its lam=0\.02 .*0\.01"):
        merge_checkpoints([str(one), str(other)], out=str(tmp_path / "m"))
    longer = _train(tmp_path / "longer", "seed=1", "episodes=5")
    with pytest.raises(ConfigError, match=r"an input's own run directory"):
        merge_checkpoints([str(one), str(longer)], out=str(tmp_path / "one"), overwrite=True)
    assert (tmp_path / "one" / "checkpoint.h5").exists()
    assert not (tmp_path / "m").exists()
    # a different budget is allowed (episodes may differ); the result says so
    res = merge_checkpoints([str(one), str(longer)], out=str(tmp_path / "m"))
    assert res["episodes"] == [3, 5]
    with pytest.raises(ConfigError, match=r"holds a run's files .* overwrite=true"):
        merge_checkpoints([str(one), str(longer)], out=str(tmp_path / "m"))
    merge_checkpoints([str(one), str(longer)], out=str(tmp_path / "m"), overwrite=True)
    # on the command line: one line, exit status 2, no traceback
    r = CliRunner().invoke(app, ["merge", str(one), str(three), f"out={tmp_path / 'n'}"])
    assert r.exit_code == 2
    assert "seeds 1 are missing" in r.output and "Traceback" not in r.output
    assert len(r.output.strip().splitlines()) == 1
    r = CliRunner().invoke(app, ["merge", str(one), str(tmp_path / "nothing.h5"), "out=x"])
    assert r.exit_code == 2 and "no such file" in r.output
