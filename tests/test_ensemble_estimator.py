"""The ensemble as an estimator (issue 11, part 2): ``pirl evaluate`` on a K > 1 checkpoint
reports the members' mean critic with its spread and the greedy policy of their mean Q, assessed
exactly like a member; and ``evaluate``'s numbers against independent computations (part 4)."""

from __future__ import annotations

import json

import h5py
import numpy as np
import pytest
import torch
from conftest import make_cfg, run_cli

from pirl_cli.jobs.critic import Critic
from pirl_cli.jobs.evaluate import evaluate_checkpoint
from pirl_cli.jobs.evaluation_scores import calibration
from pirl_cli.jobs.train import train
from pirl_cli.learn.rng import derived_generator
from pirl_cli.truth import dp
from pirl_cli.truth.montecarlo import safety_probability

KW = dict(paths=40, paths_paper100=2, seed=5)
# evaluation sets of 110 and 10001 states: sizes that are not multiples of 16 (before the
# aligned batches a member's block of such a batch could start off a 64-byte boundary)
CRITIC_SET, POLICY_SET = "odd110", "odd10001"
ODD_SETS = (f"+system.evaluation.sets.{CRITIC_SET}={{grid: [[-1.2, 1.2, 11], [-0.9, 0.9, 10]]}}",
            f"+system.evaluation.sets.{POLICY_SET}={{grid: [[-1.5, 1.5, 73], [-1.2, 1.2, 137]]}}",
            f"system.evaluation.critic={CRITIC_SET}", f"system.evaluation.policy={POLICY_SET}")


@pytest.fixture(scope="module")
def ensemble_run(tmp_path_factory):
    run = tmp_path_factory.mktemp("ens") / "run"
    train(make_cfg("progress=false", "num_seeds=3", "seed=2", "episodes=25", "tau=0.5",
                   "tau_D=0.5", *ODD_SETS), run)
    ckpt = run / "checkpoint.h5"
    return ckpt, evaluate_checkpoint(ckpt, **KW)


def test_the_ensemble_has_every_key_of_a_member(ensemble_run):
    _, res = ensemble_run
    ens, m0 = res["ensemble"], res["members"][0]
    missing = set(m0) - {"member", "seed", "episodes"} - set(ens)
    assert not missing, missing
    for key in ("critic_std_grid", "critic_min_grid", "critic_max_grid", "calibration",
                "band_coverage", "member_average"):
        assert key in ens


def test_ensemble_critic_is_the_members_mean_with_their_spread(ensemble_run):
    _, res = ensemble_run
    grids = np.stack([np.asarray(m["critic_grid"]["values"]) for m in res["members"]])
    ens = {k: np.asarray(v["values"]) if isinstance(v, dict) and "values" in v else v
           for k, v in res["ensemble"].items()}
    np.testing.assert_allclose(ens["critic_grid"], grids.mean(0), rtol=0, atol=1e-12)
    np.testing.assert_allclose(ens["critic_std_grid"], grids.std(0, ddof=1), rtol=0, atol=1e-12)
    np.testing.assert_array_equal(ens["critic_min_grid"], grids.min(0))
    np.testing.assert_array_equal(ens["critic_max_grid"], grids.max(0))
    exact = np.asarray(ens["exact_grid"])
    inside = (exact >= grids.min(0)) & (exact <= grids.max(0))
    assert ens["band_coverage"] == pytest.approx(inside.mean())
    for key in ("mse_critic_vs_exact", f"optimality_gap_{POLICY_SET}"):
        avg = np.mean([m[key] for m in res["members"]])
        assert ens["member_average"][key] == pytest.approx(avg)


def test_ensemble_policy_is_greedy_on_the_mean_q(ensemble_run):
    ckpt, res = ensemble_run
    critic = Critic.load(ckpt)
    x = torch.rand(500, 2, generator=torch.Generator().manual_seed(1)) * torch.tensor(
        [3.0, 1.8]) - torch.tensor([1.5, 0.9])
    n = torch.randint(0, 6, (500,), generator=torch.Generator().manual_seed(2))
    s = torch.cat(((n.double() * critic.system.dt)[:, None], x.double()), -1).float()
    qk = critic.model(s.unsqueeze(0).expand(critic.K, -1, -1))  # [K, B, A]
    expect = critic.system.actions[qk.mean(0).argmax(-1)].float()
    got = critic.policy("ensemble")(n, x.float())
    assert torch.equal(got, expect)
    # the ensemble's greedy-action map is the argmax of the mean Q at h = tau
    es = critic.system.eval_set(CRITIC_SET)
    a = critic.system.actions[critic.ensemble_q(0.5, es.starts).argmax(-1), 0].numpy()
    np.testing.assert_array_equal(res["ensemble"]["greedy_action_grid"]["values"],
                                  es.reshape(a))


def test_policy_mc_is_a_separate_monte_carlo_run_with_the_same_stream(ensemble_run):
    ckpt, res = ensemble_run
    critic = Critic.load(ckpt)
    es = critic.system.eval_set(CRITIC_SET)
    assert es.starts.shape[0] == 110
    n = 5
    for k in (0, 2):
        p, _ = safety_probability(critic.system, critic.policy(k), es.starts, n, KW["paths"],
                                  generator=derived_generator("mc", KW["seed"], "member",
                                                              critic.seeds[k], CRITIC_SET))
        np.testing.assert_array_equal(res["members"][k]["policy_mc_grid"]["values"],
                                      es.reshape(p))
    p, _ = safety_probability(critic.system, critic.policy("ensemble"), es.starts, n,
                              KW["paths"], generator=derived_generator("mc", KW["seed"],
                                                                       "ensemble",
                                                                       *critic.seeds, CRITIC_SET))
    np.testing.assert_array_equal(res["ensemble"]["policy_mc_grid"]["values"], es.reshape(p))


def test_exact_grid_is_dp_solve(ensemble_run):
    """Against a fresh (uncached) DP solve, not against the JSON's own fields."""
    ckpt, res = ensemble_run
    system = Critic.load(ckpt).system
    sol = dp.solve(system, 5)
    es, ps = system.eval_set(CRITIC_SET), system.eval_set(POLICY_SET)
    assert ps.starts.shape[0] == 10001
    np.testing.assert_allclose(res["members"][1]["exact_grid"]["values"],
                               es.reshape(sol.value(5, es.starts)), rtol=0, atol=1e-12)
    assert res["members"][1][f"exact_mean_{POLICY_SET}"] == pytest.approx(
        float(sol.value(5, ps.starts).mean()), abs=1e-12)


def test_evaluation_file_and_calibration_figure(ensemble_run):
    ckpt, res = ensemble_run
    with h5py.File(ckpt.with_name("evaluation.h5"), "r") as f:
        assert f["critic_grid"].shape == (3, 11, 10)
        np.testing.assert_array_equal(f["ensemble/critic_grid"][()],
                                      res["ensemble"]["critic_grid"]["values"])
        assert float(f["ensemble/summary/mse_critic_vs_exact"][()]) == pytest.approx(
            res["ensemble"]["mse_critic_vs_exact"])
        assert f["ensemble/calibration/coverage"].shape == (5,)
    assert ckpt.with_name("calibration.png").exists()
    assert res["figures"] == [str(ckpt.with_name("calibration.png"))]


def test_montecarlo_member_ensemble_gives_evaluates_numbers(ensemble_run, tmp_path):
    ckpt, res = ensemble_run
    common = ["policy=checkpoint", f"checkpoint={ckpt}", f"grid={CRITIC_SET}",
              f"paths={KW['paths']}",
              "tau=0.5", f"seed={KW['seed']}", "plot=false"]
    p = run_cli("montecarlo", *common, "member=ensemble", f"hydra.run.dir={tmp_path / 'e'}",
                "--json")
    assert p.returncode == 0, p.stderr
    np.testing.assert_array_equal(json.loads(p.stdout)["grid"]["values"],
                                  res["ensemble"]["policy_mc_grid"]["values"])
    p = run_cli("montecarlo", *common, "member=1", f"hydra.run.dir={tmp_path / 'm'}", "--json")
    assert p.returncode == 0, p.stderr
    np.testing.assert_array_equal(json.loads(p.stdout)["grid"]["values"],
                                  res["members"][1]["policy_mc_grid"]["values"])
    p = run_cli("montecarlo", *common, "member=7", f"hydra.run.dir={tmp_path / 'x'}")
    assert p.returncode == 2 and "member=7 is invalid" in p.stderr
    assert len(p.stderr.strip().splitlines()) == 1


def test_calibration_of_unbiased_normal_members_is_nominal():
    """K unbiased members with independent normal errors: the t-interval of their mean covers
    the truth at its nominal level, and [min, max] at 1 - 2^(1 - K) (to sampling error over
    40,000 points)."""
    rng = np.random.default_rng(0)
    K, S = 8, 40_000
    truth = rng.uniform(0, 1, S)
    values = truth + rng.normal(0, 0.05, (K, S))
    cal = calibration(values, truth)
    for p, c in zip(cal["levels"], cal["coverage"], strict=True):
        assert abs(c - p) < 0.01, (p, c)
    assert cal["band_nominal"] == 1 - 2.0 ** (1 - K)
    assert abs(cal["band_coverage"] - cal["band_nominal"]) < 0.003
    # a shared bias shows as under-coverage
    biased = calibration(values + 0.05, truth)
    assert all(c < p - 0.2 for p, c in zip(biased["levels"], biased["coverage"], strict=True))
