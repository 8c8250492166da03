"""The training job: determinism and learning signal on the paper's system."""

from __future__ import annotations

import numpy as np
from conftest import make_cfg

from pirl_cli.trainer import train


def _metrics(tmp, *overrides):
    res = train(make_cfg("progress=false", *overrides), tmp)
    import h5py

    with h5py.File(tmp / "metrics.h5", "r") as f:
        return res, {k: f["episodes"][k][()] for k in f["episodes"]}


def test_same_seed_same_numbers(tmp_path):
    _, a = _metrics(tmp_path / "a", "episodes=15", "seed=4")
    _, b = _metrics(tmp_path / "b", "episodes=15", "seed=4")
    _, c = _metrics(tmp_path / "c", "episodes=15", "seed=5")
    for k in a:
        np.testing.assert_array_equal(a[k], b[k])
    assert not np.array_equal(a["loss_total"], c["loss_total"])


def test_lam_zero_skips_pde_term(tmp_path):
    res, m = _metrics(tmp_path / "d", "episodes=10", "algorithm=dqn")
    assert res["lam"] == 0.0
    assert np.all(np.nan_to_num(m["loss_pde"]) == 0.0)
    assert np.all(np.nan_to_num(m["loss_total"]) == np.nan_to_num(m["loss_data"]))
