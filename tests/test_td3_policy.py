"""A TD3-PIRL member's control at evaluation (``algorithm.policy`` / ``td3_policy``): its actor's,
or the greedy rule, the best of the actor's control and the grid of the box for the member's
value (jobs/ensemble_rules.py), checked against a loop over the candidates; the greedy
member's value is its critic's at that control; members in lock step equal their standalone
policies; the export traces it; bad values are one line."""

from __future__ import annotations

import pytest
import torch
from conftest import invoke_cli, make_cfg
from test_td3 import BASE

from pirl_cli.config import ConfigError, validate_train
from pirl_cli.jobs.critic import Critic
from pirl_cli.jobs.ensemble_rules import greedy_controls, td3_policy_setting
from pirl_cli.jobs.train import train

pytestmark = pytest.mark.filterwarnings("ignore:.*torch.jit.script.*:DeprecationWarning")
DT = torch.float64


def test_greedy_controls_take_the_best_candidate_ties_to_the_actor_in_any_block_size():
    g = torch.Generator().manual_seed(0)
    J, L, d, m = 3, 50, 4, 2
    s = torch.randn(J, L, d, generator=g, dtype=DT)
    a = torch.rand(J, L, m, generator=g, dtype=DT) * 2 - 1
    grid = torch.cartesian_prod(torch.linspace(-1, 1, 3, dtype=DT),
                                torch.linspace(-1, 1, 3, dtype=DT))
    w = torch.randn(J, d + m, generator=g, dtype=DT)

    def score(sc, u):  # row j's value of controls u at sc: a member-dependent smooth function
        z = torch.cat((sc, u), -1)
        return torch.sin((z * w[:, None]).sum(-1)) - (u ** 2).sum(-1)

    got = greedy_controls(score, s, a, grid)
    for j in range(J):
        for i in range(L):
            cand = torch.cat((a[j, i][None], grid))  # the actor's control first
            z = torch.cat((s[j, i].expand(len(cand), d), cand), -1)  # row j's own weights
            q = torch.sin((z * w[j]).sum(-1)) - (cand ** 2).sum(-1)
            assert torch.equal(got[j, i], cand[int(q.argmax())])
    assert torch.equal(greedy_controls(score, s, a, grid, block=7), got)
    # a flat score: every candidate ties, and the actor's control is kept
    flat = greedy_controls(lambda sc, u: torch.zeros(u.shape[:2], dtype=DT), s, a, grid)
    assert torch.equal(flat, a)


def test_greedy_members_act_on_the_best_of_actor_and_grid_for_their_critic(tmp_path):
    from pirl_cli.jobs.export import export

    train(make_cfg(*BASE, "num_seeds=2", "episodes=12"), tmp_path / "r")
    ckpt = tmp_path / "r" / "checkpoint.h5"
    critic = Critic.load(ckpt)
    assert critic.td3_policy == "actor"  # the run's algorithm.policy, the default
    x = torch.rand(300, 2, dtype=DT, generator=torch.Generator().manual_seed(3)) * 4 - 2
    s = torch.cat((torch.full((300, 1), 0.7, dtype=DT), x), -1).float()
    pi = critic.actions(0.7, x)  # [K, B, 1]: the actors
    v_actor = critic.value(0.7, x)
    critic.td3_policy = "greedy"
    u = critic.actions(0.7, x)
    grid = critic.grid
    assert grid.shape == (11, 1)  # the targets' default grid on one control input
    for k in range(critic.K):
        cand = torch.cat((pi[k][:, None], grid.expand(300, -1, -1)), 1)  # [B, 12, 1]
        q = torch.stack([critic._q(s, cand[:, c][None].expand(critic.K, -1, -1))[k]
                         for c in range(cand.shape[1])], 1)  # member k's value, [B, 12]
        torch.testing.assert_close(u[k], cand[torch.arange(300), q.argmax(1)], rtol=0, atol=0)
        torch.testing.assert_close(critic.value(0.7, x)[k], q.max(1).values, rtol=0,
                                   atol=1e-6)
    v_greedy = critic.value(0.7, x)
    assert bool((v_greedy >= v_actor - 1e-6).all()) and bool((v_greedy > v_actor + 1e-4).any())
    assert not torch.equal(u, pi)
    # the members in lock step are their standalone greedy policies, bit for bit
    n = torch.full((300,), 7)
    both = critic.members_policy()(n, x[None].expand(2, -1, -1))
    for k in range(critic.K):
        assert torch.equal(both[k], critic.policy(k)(n, x))
    # the ensemble's rules pick among the greedy controls (median: their mean for K = 2)
    torch.testing.assert_close(critic.ensemble_actions(0.7, x), u.mean(0))
    # the export traces the greedy rule, checked bit for bit by export itself
    res = export(ckpt, out=tmp_path / "policy.pt", td3_policy="greedy", ensemble_rank="q1")
    assert res["td3_policy"] == "greedy"
    m = torch.jit.load(str(tmp_path / "policy.pt"))
    safety, ctrl = m(torch.cat((torch.full((5, 1), 0.7, dtype=DT), x[:5]), -1))
    assert ctrl.shape == (5, 1)


def test_td3_policy_is_validated_and_recorded(tmp_path):
    from pirl_cli.jobs.evaluate import evaluate_checkpoint

    with pytest.raises(ConfigError, match="td3_policy='best' is invalid"):
        td3_policy_setting("best")
    with pytest.raises(ConfigError, match="algorithm.policy"):
        validate_train(make_cfg(*BASE, "algorithm.policy=best"))
    train(make_cfg(*BASE, "num_seeds=1", "episodes=6", "algorithm.policy=greedy"), tmp_path / "r")
    ckpt = tmp_path / "r" / "checkpoint.h5"
    assert Critic.load(ckpt).td3_policy == "greedy"  # the run's setting
    import h5py

    for policy in ("actor", "greedy"):
        evaluate_checkpoint(ckpt, paths=5, paths_policy=1, exact=False, td3_policy=policy)
        with h5py.File(ckpt.with_name("evaluation.h5")) as f:
            assert f.attrs["td3_policy"] == policy
    res = invoke_cli("evaluate", str(ckpt), "td3_policy=best")
    out = res.stderr + res.stdout
    assert res.returncode != 0 and "td3_policy='best' is invalid" in out and "Traceback" not in out


def test_montecarlo_defaults_to_evaluates_ensemble_rule():
    """``pirl montecarlo policy=checkpoint member=ensemble`` simulates the ensemble policy that
    ``pirl evaluate`` reports, unless told otherwise (its config once said q1 while evaluate's
    default was the median)."""
    from hydra import compose, initialize_config_module

    from pirl_cli.jobs.ensemble_rules import ENSEMBLE_RANK

    with initialize_config_module("pirl_cli.conf", version_base="1.3"):
        cfg = compose("montecarlo")
    assert cfg.ensemble_rank == ENSEMBLE_RANK and cfg.td3_policy is None
