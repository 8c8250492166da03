"""Issue 22 item 4: logger=tensorboard writes every metrics column per member and the
ensemble's mean while training; without the extra it is a one-line error naming the install."""

from __future__ import annotations

import math

import numpy as np
import pytest
from conftest import make_cfg

from pirl_cli.errors import ConfigError
from pirl_cli.jobs import tensorboard as tb
from pirl_cli.storage import METRIC_COLUMNS


def test_missing_extra_is_one_line_naming_the_install(monkeypatch):
    monkeypatch.setattr(tb.importlib.util, "find_spec", lambda name: None)
    with pytest.raises(ConfigError) as err:
        tb.check_logger("tensorboard")
    assert "pip install 'pirl-cli[tensorboard]'" in str(err.value)
    assert "\n" not in str(err.value)
    with pytest.raises(ConfigError, match="logger='wandb' is invalid"):
        tb.check_logger("wandb")
    tb.check_logger("none")  # no extra needed


def test_every_column_of_every_member_and_the_ensemble(tmp_path):
    pytest.importorskip("tensorboard")
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    from pirl_cli.jobs.train import train

    cfg = make_cfg("episodes=80", "num_seeds=2", "tau=0.5", "tau_D=0.5", "progress=false",
                   "algorithm.learning_starts=16")
    logger = tb.TensorBoardLogger(tmp_path)
    try:
        train(cfg, tmp_path, on_progress=logger)
    finally:
        logger.close()
    from pirl_cli.storage import read_metrics

    table, counts = read_metrics(tmp_path / "metrics.h5")
    ea = EventAccumulator(str(tmp_path), size_guidance={"scalars": 0})
    ea.Reload()
    tags = set(ea.Tags()["scalars"])
    for col in METRIC_COLUMNS:
        for prefix in ("member0", "member1", "ensemble"):
            assert f"{prefix}/{col}" in tags, (prefix, col)
    for k in range(2):  # the member's curve is its metrics.h5 column (float32 in the events)
        pts = ea.Scalars(f"member{k}/return")
        assert [p.step for p in pts] == list(range(1, int(counts[k]) + 1))
        np.testing.assert_allclose([p.value for p in pts], table["return"][k, :counts[k]],
                                   rtol=1e-6)
    loss = table["loss_total"][:, :int(counts.min())]
    ens = {p.step: p.value for p in ea.Scalars("ensemble/loss_total")}
    for e in range(loss.shape[1]):  # the mean of the members' finite values
        vals = loss[:, e][np.isfinite(loss[:, e])]
        if vals.size:
            assert math.isclose(ens[e + 1], float(vals.mean()), rel_tol=1e-6)
        else:
            assert e + 1 not in ens  # no update yet: no point
