"""``pirl evaluate`` scores the critic where its value is defined (issue 20 item 5) and records
the checkpoint it was computed from (issue 22 item 1).

The headline critic MSEs (``mse_critic_vs_exact``, ``mse_critic_vs_mc``) are over the critic
set's states in C minus T; their ``_all_states`` twins over every state. reach1d's critic set
``grid25`` on ``[-4, 2]`` holds one state on dC (``x = -4``, outside the open C) and one in the
target (``x = 2``), so the two differ there; both are recomputed here from the saved grids and the
system's own set indicators, not from the evaluation's scalars.
"""

from __future__ import annotations

import hashlib

import h5py
import numpy as np
import pytest
from conftest import make_cfg

from pirl_cli.jobs.critic import Critic
from pirl_cli.jobs.evaluate import evaluate_checkpoint
from pirl_cli.jobs.train import train


@pytest.fixture(scope="module")
def reach_run(tmp_path_factory):
    run = tmp_path_factory.mktemp("scoring") / "run"
    train(make_cfg("system=reach1d", "progress=false", "num_seeds=2", "seed=4", "episodes=6",
                   "tau=0.5", "tau_D=0.5"), run)
    ckpt = run / "checkpoint.h5"
    return ckpt, evaluate_checkpoint(ckpt, paths=60, paths_policy=4, seed=1)


def _scored(ckpt) -> np.ndarray:
    system = Critic.load(ckpt).system
    es = system.eval_set("grid25")
    return (system.is_safe(es.starts) & ~system.in_target(es.starts)).numpy()


def test_the_set_has_states_outside_c_minus_t(reach_run):
    ckpt, res = reach_run
    scored = _scored(ckpt)
    assert scored.size == 25 and 0 < scored.sum() < 25
    assert res["critic_mse_states"] == "C minus T"
    assert res["critic_set_scored_states"] == int(scored.sum())
    assert res["critic_set_states"] == 25


def test_headline_mse_is_over_c_minus_t_and_the_full_set_figure_beside_it(reach_run):
    ckpt, res = reach_run
    scored = _scored(ckpt)
    for est in (*res["members"], res["ensemble"]):
        c = np.asarray(est["critic_grid"]["values"])
        e = np.asarray(est["exact_grid"]["values"])
        p = np.asarray(est["policy_mc_grid"]["values"])
        se = np.asarray(est["policy_mc_se_grid"]["values"])
        assert est["mse_critic_vs_exact"] == pytest.approx(np.mean((c - e)[scored] ** 2),
                                                          rel=1e-12)
        assert est["mse_critic_vs_exact_all_states"] == pytest.approx(np.mean((c - e) ** 2),
                                                                     rel=1e-12)
        assert est["mse_critic_vs_mc"] == pytest.approx(np.mean((c - p)[scored] ** 2),
                                                       rel=1e-12)
        assert est["mse_critic_vs_mc_all_states"] == pytest.approx(np.mean((c - p) ** 2),
                                                                  rel=1e-12)
        d = (c - p)[scored]
        assert est["mse_critic_vs_mc_se"] == pytest.approx(
            np.sqrt(np.sum((2 * d * se[scored]) ** 2)) / d.size, rel=1e-12)
        # the two figures are different numbers on this set (an untrained critic is not 0 at
        # x = -4 nor 1 at x = 2)
        assert est["mse_critic_vs_exact"] != est["mse_critic_vs_exact_all_states"]


def test_evaluation_file_carries_both_and_the_checkpoint_hash(reach_run):
    ckpt, res = reach_run
    want = hashlib.sha256(ckpt.read_bytes()).hexdigest()
    assert res["checkpoint_sha256"] == want
    with h5py.File(ckpt.with_name("evaluation.h5"), "r") as f:
        assert f.attrs["checkpoint_sha256"] == want
        assert f.attrs["critic_mse_states"] == "C minus T"
        for key in ("mse_critic_vs_exact", "mse_critic_vs_exact_all_states",
                    "mse_critic_vs_mc", "mse_critic_vs_mc_all_states"):
            np.testing.assert_array_equal(f[f"summary/{key}"][()],
                                          [m[key] for m in res["members"]])
            assert float(f[f"ensemble/summary/{key}"][()]) == res["ensemble"][key]
