"""The training job: determinism and learning signal on the paper's system."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import make_cfg

from pirl_cli.jobs.train import train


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


@pytest.mark.slow
def test_a_short_ensemble_learns_the_safety_probability(tmp_path):
    """Training learns (a regression guard, `make test-all`): 4 seeds x 1500 episodes on the
    paper's system, with the learning rate decayed over those 1500, give a critic close to the
    exact Psi* and a near-optimal ensemble policy. Bounds about twice what seeds 0-3 gave
    (ensemble MSE 0.013, worst member 0.030, ensemble gap -0.0006); this test uses seeds
    100-103, outside the tuning seeds and the report's."""
    from pirl_cli.jobs.evaluate import evaluate_checkpoint

    train(make_cfg("progress=false", "num_seeds=4", "seed=100", "episodes=1500",
                   "algorithm.lr_decay_episodes=1500"), tmp_path)
    res = evaluate_checkpoint(tmp_path / "checkpoint.h5", paths=300, paths_paper100=20)
    ens = res["ensemble"]
    assert ens["mse_critic_vs_exact"] < 0.03, ens["mse_critic_vs_exact"]
    assert ens["optimality_gap_paper100"] < 0.01, ens["optimality_gap_paper100"]
    assert ens["mse_critic_vs_exact"] < ens["member_average"]["mse_critic_vs_exact"]
    assert max(m["mse_critic_vs_exact"] for m in res["members"]) < 0.06


def test_a_checkpoint_saved_before_later_keys_existed_loads_and_resumes(tmp_path):
    """A checkpoint whose config lacks the keys added later (network.normalize_inputs,
    algorithm.double_q, boundary_actions, target_q, family, value) is read with the schema's
    defaults for them (issue 21): it evaluates and resumes."""
    import h5py
    from omegaconf import OmegaConf

    from pirl_cli.jobs.critic import Critic

    train(make_cfg("progress=false", "episodes=3", "tau_D=0.5", "algorithm.learning_starts=8"),
          tmp_path / "a")
    ckpt = tmp_path / "a" / "checkpoint.h5"
    with h5py.File(ckpt, "r+") as f:
        c = OmegaConf.create(str(f.attrs["config"]))
        del c.network["normalize_inputs"]
        for key in ("double_q", "boundary_actions", "target_q", "family", "value"):
            del c.algorithm[key]
        f.attrs["config"] = OmegaConf.to_yaml(c)
    critic = Critic.load(ckpt)
    assert critic.family == "dqn" and critic.cfg.algorithm.boundary_actions == "greedy"
    ov = [f"resume={ckpt}", "episodes=5"]
    assert train(make_cfg(*ov), tmp_path / "b", overrides=ov)["episodes"] == 5
