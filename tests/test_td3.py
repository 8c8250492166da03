"""TD3-PIRL (issue 13): the critics' PDE residual and its gradient from the fused workspace with
inputs [h, x, a] (tangents zero on a) against autograd and torch.func; a member equals its
standalone run; exact resume; the actor stays in the control box; evaluation of the actor."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from conftest import make_cfg
from test_derivatives import TwistedNoise
from torch.func import hessian, jacfwd

from pirl_cli.config import validate_train
from pirl_cli.jobs.critic import Critic, TD3Critic
from pirl_cli.jobs.train import build_trainer, train
from pirl_cli.learn.controls import squash
from pirl_cli.learn.losses import fused_terms_and_grad
from pirl_cli.learn.model import EnsembleMLP
from pirl_cli.learn.workspace import JetWorkspace
from pirl_cli.storage import METRIC_COLUMNS

pytestmark = pytest.mark.filterwarnings("ignore:.*torch.jit.script.*:DeprecationWarning")
DT = torch.float64


def _critic(K=2, seed=0, hidden=(7, 6)) -> EnsembleMLP:
    gens = [torch.Generator().manual_seed(seed + k) for k in range(K)]
    net = EnsembleMLP(4, list(hidden), 1, "tanh", gens, dtype=DT)  # [h, x1, x2, a] -> Q
    with torch.no_grad():
        net.theta.mul_(2.0)
    return net


def _batch(K, nD, nP, nB, seed=3):
    g = torch.Generator().manual_seed(seed)
    r = lambda *s: torch.rand(*s, generator=g, dtype=DT) * 2 - 1  # noqa: E731
    return dict(s_D=r(K, nD, 4), y_D=r(K, nD), s_P=r(K, nP, 3), u_P=r(K, nP, 1),
                s_B=r(K, nB, 4), target_B=(r(K, nB) > 0).to(DT))


def _reference(net, system, bt, lam, mu):
    """Autograd, per member: Q([s, a]) with the PDE residual in s only (a = a* a constant),
    ``W_P = dQ/ds f~ + 1/2 sum_j sigma~_j^T d2Q/ds2 sigma~_j`` by torch.func."""
    K = net.K
    total = torch.zeros((), dtype=DT)
    terms = []
    for k in range(K):
        th = net.theta[k:k + 1]

        def q(inp, th=th):  # [d] -> scalar
            return net(inp.view(1, 1, -1), th).view(())

        qD = torch.stack([q(s) for s in bt["s_D"][k]])
        data = ((qD - bt["y_D"][k]) ** 2).mean()
        qB = torch.stack([q(s) for s in bt["s_B"][k]])
        bound = ((qB - bt["target_B"][k]) ** 2).mean()
        res = []
        for s, u in zip(bt["s_P"][k], bt["u_P"][k], strict=True):
            f = lambda sx, u=u: q(torch.cat((sx, u)))  # noqa: E731  (the action held fixed)
            J, H = jacfwd(f)(s), hessian(f)(s)
            x = s[1:][None]
            v = torch.cat((-torch.ones(1, dtype=DT), system.drift(x, u[None])[0]))
            sig = torch.cat((torch.zeros(1, system.noise_dim, dtype=DT),
                             system.diffusion(x, u[None])[0]), 0)  # [d, w]
            res.append(J @ v + 0.5 * torch.einsum("dj,de,ej->", sig, H, sig))
        pde = (torch.stack(res) ** 2).mean()
        terms.append(torch.stack((data, pde, bound)))
        total = total + data + lam * pde + mu * bound
    (grad,) = torch.autograd.grad(total, net.theta)
    return torch.stack(terms), grad


def _fused(net, system, bt, lam, mu):
    K, nD, nP, nB = net.K, bt["s_D"].shape[1], bt["s_P"].shape[1], bt["s_B"].shape[1]
    ws = JetWorkspace(net, nB, nP, nD, system.noise_dim, True)
    ws.s_BP.copy_(torch.cat((bt["s_B"], torch.cat((bt["s_P"], bt["u_P"]), -1)), 1))
    theta = net.theta.detach()
    ws.greedy(theta)
    return fused_terms_and_grad(
        ws, system, theta, ws.zg[-1][:, :nB], s_D=bt["s_D"],
        a_D=torch.zeros(K, nD, dtype=torch.long), y_D=bt["y_D"],
        s_P=ws.acts[0][:, ws.p0:ws.p1], a_P=torch.zeros(K, nP, dtype=torch.long), a_B=None,
        target_B=bt["target_B"], lam=lam, mu=mu, u_P=bt["u_P"])


def test_critic_residual_and_gradient_match_autograd():
    """The general diffusion (state- and action-dependent, 2 x 3) of the DQN's derivative
    tests, with the action an input of the critic."""
    net, system = _critic(), TwistedNoise()
    bt = _batch(2, 3, 4, 3)
    lam, mu = 0.7, 1.3
    terms, grad = _fused(net, system, bt, lam, mu)
    ref_terms, ref_grad = _reference(net, system, bt, lam, mu)
    assert torch.allclose(terms[:, :3], ref_terms.detach(), atol=1e-12, rtol=1e-10)
    assert ref_terms[:, 1].min() > 1e-4  # the residual is not trivially zero
    scale = ref_grad.abs().max()
    assert torch.allclose(grad, ref_grad, atol=1e-10 * scale, rtol=0)


def test_tangents_on_the_action_input_are_zero():
    """A critic that depends on the action only: the PDE residual is then dQ/dh * (-1) = 0 for
    every point, whatever the drift: the action input gets no tangent."""
    system = TwistedNoise()
    net = _critic(K=1, hidden=(5,))
    with torch.no_grad():  # zero the first layer's weights on h and x
        W, _ = net.layers()[0]
        W[:, :3, :] = 0.0
    bt = _batch(1, 2, 5, 2)
    terms, _ = _fused(net, system, bt, 1.0, 1.0)
    assert float(terms[0, 1]) < 1e-28


BASE = ("algorithm=td3_pirl", "progress=false", "checkpoint_every=1000",
        "algorithm.learning_starts=32", "algorithm.eps_decay=2e-2", "algorithm.eps_min=0.05",
        "algorithm.lr_final=1e-5", "algorithm.lr_decay_episodes=20", "tau_D=1.0")
# TD3-PIRL before issue 23's defaults: the PDE at a* = pi(s) with the boundary terms, clipped
# double-Q targets from the target actor, eta 1e-3 (the tests of the PDE's and the targets'
# mechanics start from it)
PDE_TD3 = ("algorithm.physics=pde", "algorithm.mu=1.0", "algorithm.target_max=actor",
           "algorithm.target_q=min", "algorithm.clip_targets=false", "algorithm.eta=1e-3")


def _run(*overrides, episodes=30):
    cfg = make_cfg(*BASE, *overrides)
    tr = build_trainer(cfg)
    while int(tr.episodes_done.min()) < episodes:
        tr.step(episodes)
    return tr


def _same(a, b):
    return len(a) == len(b) and all(x == y or (math.isnan(x) and math.isnan(y))
                                    for ra, rb in zip(a, b, strict=True)
                                    for x, y in zip(ra, rb, strict=True))


# batch sizes that are not multiples of 16 rows (every buffer of the workspace, the TD target's
# batch and the actor's batch): before the aligned layout, member k's blocks of such buffers
# started off a 64-byte boundary
ODD_BATCHES = ("algorithm.batch_data=50", "algorithm.batch_pde=37", "algorithm.batch_boundary=21")


def test_member_equals_standalone_run_bit_for_bit():
    ens = _run("num_seeds=3", "seed=4", *ODD_BATCHES)
    assert int(ens.updates.min()) > 0
    for k in (0, 2):
        solo = _run("num_seeds=1", f"seed={4 + k}", *ODD_BATCHES)
        assert _same(ens.records[k], solo.records[0])
        st_e, st_s = ens.state(), solo.state()
        for grp in ("weights", "actor"):
            for name, leaf in st_e[grp].items():
                for wb in ("W", "b"):
                    assert torch.equal(leaf[wb][k], st_s[grp][name][wb][0]), (grp, name, wb)
        assert torch.equal(st_e["target"]["theta"][k], st_s["target"]["theta"][0])
        assert torch.equal(st_e["target"]["phi"][k], st_s["target"]["phi"][0])
        assert torch.equal(st_e["optim_actor"]["m"][k], st_s["optim_actor"]["m"][0])


def test_resume_continues_exactly(tmp_path):
    def tables(run):
        import h5py

        with h5py.File(run / "metrics.h5") as f:
            return {c: f["episodes"][c][()] for c in f["episodes"]}

    base = [*BASE, "num_seeds=2", "seed=1"]
    train(make_cfg(*base, "episodes=24"), tmp_path / "straight")
    train(make_cfg(*base, "episodes=12", "snapshots=[6]"), tmp_path / "first")
    ov = [f"resume={tmp_path / 'first' / 'checkpoint.h5'}", "episodes=24"]
    train(make_cfg(*ov), tmp_path / "resumed", overrides=ov)
    a, b = tables(tmp_path / "straight"), tables(tmp_path / "resumed")
    for c in a:
        np.testing.assert_array_equal(a[c], b[c], err_msg=c)
    import h5py

    with h5py.File(tmp_path / "first" / "checkpoint_ep6.h5") as f:
        assert f["episodes"][()].tolist() == [6, 6]
        assert f["weights/layer0/W"].shape[:2] == (2, 2)  # [member, twin, ...]


def test_actor_controls_stay_in_the_box_and_evaluate_simulates_the_actor(tmp_path):
    train(make_cfg(*BASE, "num_seeds=2", "episodes=12"), tmp_path / "r")
    critic = Critic.load(tmp_path / "r" / "checkpoint.h5")
    assert isinstance(critic, TD3Critic) and critic.K == 2
    x = torch.rand(300, 2, dtype=DT) * 6 - 3
    for member in (0, 1, "ensemble"):
        u = critic.policy(member)(torch.full((300,), 7), x)
        assert u.shape == (300, 1) and float(u.abs().max()) <= 1.0
    # the value is Q(s, pi(s)) of the twins' mean (algorithm.value, the default) or minimum;
    # the ensemble's control is the median of the members' pi (K = 2: their mean), or with
    # ensemble_rank=q1 one of them
    assert critic.value_of == "mean"
    v = critic.value(0.7, x[:5])
    a = critic.actions(0.7, x[:5])
    s = torch.cat((torch.full((5, 1), 0.7, dtype=DT), x[:5]), -1).float()
    assert torch.allclose(v, critic._q(s, a.float()))
    critic.value_of = "min"
    v_min = critic.value(0.7, x[:5])
    assert bool((v_min <= v).all()) and not torch.equal(v_min, v)
    critic.value_of = "mean"
    ens = critic.ensemble_actions(0.7, x[:5])
    assert critic.ensemble_rank == "median" and torch.allclose(ens, a.mean(0))
    critic.ensemble_rank = "q1"
    ens = critic.ensemble_actions(0.7, x[:5])
    assert all(any(torch.allclose(ens[b], a[k, b]) for k in range(2)) for b in range(5))
    from pirl_cli.jobs.evaluate import evaluate_checkpoint

    res = evaluate_checkpoint(tmp_path / "r" / "checkpoint.h5", paths=20, paths_policy=2,
                              exact=False)
    assert "ensemble" in res and len(res["members"]) == 2


def test_squash_maps_onto_the_box():
    z = torch.tensor([[-50.0, 0.0, 50.0]]).T
    u = squash(z, torch.tensor([0.5]), torch.tensor([1.5]))
    assert torch.allclose(u[:, 0], torch.tensor([-1.0, 0.5, 2.0]))


def test_target_q_mean_changes_the_td_target_and_is_validated():
    """``algorithm.target_q=mean``: the TD target takes the twins' mean (>= their min), so the
    same seed trains differently; anything but min/mean is a one-line config error."""
    from pirl_cli.config import ConfigError

    a = _run("num_seeds=1", "seed=3", *PDE_TD3, episodes=12)
    b = _run("num_seeds=1", "seed=3", *PDE_TD3, "algorithm.target_q=mean", episodes=12)
    assert a.target_min_weight == 1.0 and b.target_min_weight == 0.0
    assert not torch.equal(a.theta, b.theta)
    with pytest.raises(ConfigError, match="algorithm.target_q"):
        validate_train(make_cfg(*BASE, "algorithm.target_q=max"))


@pytest.mark.parametrize("target_max", ["actor", "grid"])
def test_target_q_blend_is_the_weighted_twins_and_its_ends_are_min_and_mean(target_max):
    """``algorithm.target_q=blend``: the target twins' ``beta min + (1 - beta) mean`` (WD3) at
    every candidate, then the max over the grid's: against the two twins' values computed here
    at the same target actions. ``beta = 1`` and ``0`` give min's and mean's targets bit for bit;
    a weight outside [0, 1] is a one-line config error."""
    from pirl_cli.config import ConfigError

    extra = ("algorithm.target_max=grid",) if target_max == "grid" else ()
    tr = _run("num_seeds=2", "seed=3", *PDE_TD3, *extra, "algorithm.target_q=blend",
              "algorithm.target_q_blend=0.3", episodes=4)
    assert tr.target_min_weight == 0.3
    g = torch.Generator().manual_seed(0)
    s2 = torch.rand(tr.K, 40, 1 + tr.state_dim, generator=g, dtype=tr.theta.dtype)
    a2 = torch.rand(tr.K, 40, tr.control_dim, generator=g, dtype=tr.theta.dtype)
    with torch.no_grad():
        if target_max == "grid":
            q = tr._on_grid(s2, a2, lambda s, a: tr.q_pair(tr.theta_hat, s, a, fast=True))
        else:
            q = tr.q_pair(tr.theta_hat, s2, a2, fast=True)
        lo, mid = q.min(0).values, q.mean(0)
        want = 0.3 * lo + 0.7 * mid
        if target_max == "grid":
            want, lo, mid = want.max(-1).values, lo.max(-1).values, mid.max(-1).values
        clip = (lambda v: v.clamp(0.0, 1.0)) if tr.settings.clip_targets else (lambda v: v)
        assert torch.allclose(tr.target_value(s2, a2), clip(want), atol=1e-12)
        tr.target_min_weight = 1.0
        assert torch.equal(tr.target_value(s2, a2), clip(lo))
        tr.target_min_weight = 0.0
        assert torch.equal(tr.target_value(s2, a2), clip(mid))
    with pytest.raises(ConfigError, match="algorithm.target_q_blend"):
        validate_train(make_cfg(*BASE, "algorithm.target_q=blend", "algorithm.target_q_blend=1.5"))


def test_presquash_penalty_is_zero_inside_z_max_and_pulls_saturated_actors_back():
    """The actor loss is ``-mean Q_1(s, pi(s))`` while ``|z| <= z_max``; beyond it the penalty
    ``beta mean relu(|z| - z_max)^2`` is added, and its gradient lowers ``|z|`` (where tanh is
    flat and the critic's gradient through it has vanished)."""
    tr = build_trainer(make_cfg(*BASE, "num_seeds=2", "algorithm.presquash_penalty=0.5",
                                "algorithm.presquash_max=1.0"))
    tr_off = build_trainer(make_cfg(*BASE, "num_seeds=2", "algorithm.presquash_penalty=0"))
    s = torch.cat((torch.rand(2, 50, 1), torch.rand(2, 50, 2) * 4 - 2), -1)
    theta = tr.theta.detach()[:2]
    phi = tr.phi.detach().clone()
    z = tr.actor(s, phi)[..., :1]
    assert float(z.abs().max()) < 1.0  # the default init: inside z_max, no penalty
    assert torch.equal(tr.actor_loss(phi, theta, s), tr_off.actor_loss(phi, theta, s))
    # a saturated actor: scale the last layer's weights up
    big = phi.clone()
    off, fi, fo = tr.actor._shapes[-1]
    big[:, off:off + fi * fo + fo] *= 200.0
    z = tr.actor(s, big)[..., :1]
    assert float((z.abs() > 5).float().mean()) > 0.5
    excess = torch.relu(z.abs() - 1.0).square().mean((-2, -1))
    gap = tr.actor_loss(big, theta, s) - tr_off.actor_loss(big, theta, s)
    assert torch.allclose(gap, 0.5 * excess, rtol=1e-5)
    big.requires_grad_(True)
    (g,) = torch.autograd.grad(tr.actor_loss(big, theta, s).sum(), big)
    with torch.no_grad():  # a small step down the gradient reduces |z|
        z_after = tr.actor(s, big - 1e-3 * g / g.abs().max())[..., :1]
    assert float(z_after.abs().mean()) < float(z.abs().mean())


def test_actor_greedy_pulls_the_actor_toward_the_grids_best_control_for_q1():
    """``algorithm.actor_greedy=kappa`` adds ``kappa mean_s 1[Q_1(s, a_g) > Q_1(s, pi(s))]
    |(pi(s) - a_g) / r|^2`` to each member's actor loss, ``a_g`` the best grid control for
    the member's own ``Q_1``: checked against a loop over the candidates; a small step down
    its gradient moves the actor toward ``a_g``; 0 adds nothing;
    without a grid it is a one-line error."""
    from pirl_cli.config import ConfigError

    grid_on = ("num_seeds=2", "algorithm.target_max=grid", "algorithm.target_levels=5")
    tr = _run(*grid_on, "algorithm.actor_greedy=0.5", episodes=30)  # trains with the pull
    g = torch.Generator().manual_seed(1)
    s = torch.cat((torch.rand(2, 400, 1, generator=g), torch.rand(2, 400, 2, generator=g) * 4 - 2),
                  -1).to(tr.dtype)
    theta = tr.theta.detach()[:2]
    phi = tr.phi.detach().clone()
    with torch.no_grad():
        pi = tr.act(phi, s)  # [2, 40, 1]
        cands = [pi] + [tr.target_grid[j].expand(2, 400, 1) for j in range(5)]
        # the inference forward, as the pull's own (within ~5e-7 of the training forward:
        # a near-tie could then pick another candidate on another CPU)
        q = torch.stack([tr.critic(torch.cat((s, a), -1), theta, True)[..., 0] for a in cands])
        best = q.argmax(0)  # [2, 40]
        a_g = torch.stack(cands)[best, torch.arange(2)[:, None], torch.arange(400)]
        want = ((best > 0).to(tr.dtype) * ((pi - a_g) / tr.half).square().sum(-1)).mean(-1)
    assert bool((best > 0).any()) and bool((best == 0).any())  # both cases occur
    with_pull = tr.actor_loss(phi, theta, s)
    tr.greedy_pull = 0.0  # kappa = 0: the loss without the pull
    got = with_pull - tr.actor_loss(phi, theta, s)
    assert torch.allclose(got, 0.5 * want, rtol=1e-5, atol=1e-7)
    # the pull's own gradient brings the pulled controls nearer their a_g
    p = phi.clone().requires_grad_(True)
    (gp,) = torch.autograd.grad(tr._greedy_pull(theta, s, tr.act(p, s)).sum(), p)
    with torch.no_grad():
        pulled = best > 0
        before = (pi - a_g).abs()[..., 0][pulled].mean()
        after = (tr.act(phi - 1e-2 * gp / gp.abs().max(), s) - a_g).abs()[..., 0][pulled].mean()
    assert float(after) < float(before)
    with pytest.raises(ConfigError, match="algorithm.actor_greedy"):
        validate_train(make_cfg(*BASE, "algorithm.target_max=actor", "algorithm.actor_greedy=1"))
    with pytest.raises(ConfigError, match="algorithm.actor_greedy"):
        validate_train(make_cfg(*BASE, "algorithm.actor_greedy=-1"))


def test_actor_states_add_the_bellman_points_in_c_so_the_actor_learns_beyond_tau_d():
    """``algorithm.actor_states=data_bellman``: the actor's loss runs over ``S_D`` and the
    step's Bellman points ``(n dt, x)``, the latter weighted ``1[x in C, n >= 1]``; the loss is
    the weighted mean (checked against the masked states' plain mean); ``data`` keeps
    ``S_D`` alone; without the Bellman term it is a one-line error."""
    from pirl_cli.config import ConfigError

    tr = _run("num_seeds=2", "tau=2.0", "algorithm.actor_states=data_bellman", episodes=3)
    inputs = tr._inputs  # the step loop's tables, at the members' current rows
    row = inputs.row(tr.streams.pos)
    s_D = torch.rand(2, 5, 3, dtype=tr.dtype)
    s_A, w = tr.actor_states(inputs, row, s_D)
    steps, x = inputs.at(inputs.bel_steps, row), inputs.at(inputs.bel_x, row)
    assert s_A.shape == (2, 5 + steps.shape[1], 3) and torch.equal(s_A[:, :5], s_D)
    assert torch.allclose(s_A[:, 5:, 0], steps.to(tr.dtype) * tr.system.dt)
    assert torch.equal(s_A[:, 5:, 1:], x)
    want_w = (tr.system.is_safe(x) & (steps >= 1)).to(tr.dtype)
    assert torch.equal(w[:, 5:], want_w) and bool((w[:, :5] == 1).all())
    assert 0 < float(want_w.mean()) < 1  # both kinds of points occur
    theta, phi = tr.theta.detach()[:2], tr.phi.detach()
    got = tr.actor_loss(phi, theta, s_A, w)
    for k in range(2):  # the weighted mean is the plain mean over the marked states
        keep = w[k] > 0
        one = tr.actor_loss(phi, theta, s_A[:, keep[None].expand(2, -1)[k]].reshape(2, -1, 3))
        assert torch.allclose(got[k], one[k], rtol=1e-6, atol=1e-7)
    tr_data = _run("num_seeds=2", "tau=2.0", episodes=1)
    assert tr_data.actor_states(inputs, row, s_D) == (s_D, None)
    with pytest.raises(ConfigError, match="algorithm.actor_states"):
        validate_train(make_cfg(*BASE, *PDE_TD3, "algorithm.actor_states=data_bellman"))
    with pytest.raises(ConfigError, match="algorithm.actor_states"):
        validate_train(make_cfg(*BASE, "algorithm.actor_states=bellman"))


def test_ensemble_ranks_members_controls_by_mean_q1_or_by_mean_value(tmp_path):
    """The TD3 ensemble's control is the member control with the best mean first twin
    ``Q_1`` over the members (``ensemble_rank=q1``), or the best mean value
    (``value``: the twins' mean, ``algorithm.value``), each checked against a per-member loop;
    its critic is the members' mean value at that control; the setting is recorded in
    evaluation.h5 and a bad value is one line on evaluate and montecarlo."""
    from conftest import invoke_cli

    from pirl_cli.jobs.evaluate import evaluate_checkpoint

    train(make_cfg(*BASE, "num_seeds=3", "episodes=12"), tmp_path / "r")
    ckpt = tmp_path / "r" / "checkpoint.h5"
    critic = Critic.load(ckpt)
    K = critic.K
    assert K == 3 and critic.ensemble_rank == "median"
    with torch.no_grad():  # second twins unlike the first, so that the two rules disagree
        g = torch.Generator().manual_seed(1)
        critic.critic.theta[K:] = torch.randn(critic.critic.theta[K:].shape, generator=g)
    x = torch.rand(400, 2, dtype=DT, generator=torch.Generator().manual_seed(5)) * 4 - 2
    s = torch.cat((torch.full((400, 1), 0.7, dtype=DT), x), -1).float()
    pis = critic.actions(0.7, x)  # [K (candidate), B, 1]

    def twin(t, k, a):  # twin t of member k at controls a [B, 1]
        i = t * K + k  # the networks are stored twin-major (TD3Critic.__init__)
        return critic.critic(torch.cat((s, a), -1)[None], critic.critic.theta[i:i + 1])[0, :, 0]

    q1 = torch.stack([sum(twin(0, k, pis[c]) for k in range(K)) / K for c in range(K)])
    val = torch.stack([sum((twin(0, k, pis[c]) + twin(1, k, pis[c])) / 2 for k in range(K)) / K
                       for c in range(K)])
    for rank, score in (("q1", q1), ("value", val)):
        critic.ensemble_rank = rank
        best = score.argmax(0)
        u = critic.ensemble_actions(0.7, x)
        torch.testing.assert_close(u, pis[best, torch.arange(400)])
        fast = critic.policy("ensemble", "exact")(torch.full((400,), 7), x)
        assert torch.equal(fast, u.to(fast.dtype))
        q_ens = critic.ensemble_q_value(0.7, x)
        at_u = torch.stack([val[best[b], b] for b in range(400)])
        torch.testing.assert_close(q_ens, at_u, rtol=0, atol=1e-6)
    assert not torch.equal(q1.argmax(0), val.argmax(0))  # the two rules are different rules
    kw = dict(paths=5, paths_policy=1, exact=False)
    import h5py

    for rank in ("q1", "value"):
        evaluate_checkpoint(ckpt, ensemble_rank=rank, **kw)
        with h5py.File(ckpt.with_name("evaluation.h5")) as f:
            assert f.attrs["ensemble_rank"] == rank
    for args in (("evaluate", str(ckpt), "ensemble_rank=twins"),
                 ("montecarlo", "policy=checkpoint", f"checkpoint={ckpt}", "member=ensemble",
                  "ensemble_rank=twins", f"hydra.run.dir={tmp_path / 'mc'}")):
        res = invoke_cli(*args)
        out = res.stderr + res.stdout
        assert res.returncode != 0 and "ensemble_rank='twins' is invalid" in out, out
        assert "Traceback" not in out
    assert not (tmp_path / "mc").exists()


def test_target_max_grid_takes_the_best_of_the_actor_and_a_grid_of_the_box():
    """``algorithm.target_max=grid`` (issue 23): the TD target's bootstrapped value is
    ``max_{a'} min_i Qhat_i(s', a')`` over the smoothed target action and the product grid of
    ``target_levels`` values per input, checked against one ``q_pair`` call per candidate; it
    is at least the actor-only target; the grid holds the box's corners; bad settings are one
    line."""
    from pirl_cli.config import ConfigError
    from pirl_cli.learn.controls import control_grid

    grid = control_grid(torch.tensor([-1.0, 0.0]), torch.tensor([1.0, 2.0]), 3)
    assert grid.shape == (9, 2)
    assert {tuple(r) for r in grid.tolist()} == {(a, b) for a in (-1.0, 0.0, 1.0)
                                                for b in (0.0, 1.0, 2.0)}
    for target_q in ("min", "mean"):
        tr = _run("num_seeds=2", "seed=4", "algorithm.target_max=grid",
                  "algorithm.clip_targets=false", "algorithm.target_levels=4",
                  f"algorithm.target_q={target_q}", episodes=6)
        assert tr.target_grid.shape == (4, 1)
        g = torch.Generator().manual_seed(0)
        s2 = torch.rand(2, 7, 3, generator=g, dtype=tr.dtype)
        a2 = torch.rand(2, 7, 1, generator=g, dtype=tr.dtype) * 2 - 1
        with torch.no_grad():
            got = tr.target_value(s2, a2)
            cands = [a2] + [tr.target_grid[j].expand(2, 7, 1) for j in range(4)]
            per = []
            for a in cands:
                q = tr.q_pair(tr.theta_hat, s2, a)
                per.append(q.min(0).values if target_q == "min" else q.mean(0))
            want = torch.stack(per).max(0).values
            tr.target_max_grid = False  # the actor's a' only (TD3)
            actor_only = tr.target_value(s2, a2)
        assert torch.allclose(got, want, atol=1e-6, rtol=0)
        assert torch.allclose(actor_only, per[0], atol=1e-6, rtol=0)
        assert bool((got >= actor_only - 1e-6).all()) and bool((got > actor_only + 1e-4).any())
    for bad in ("algorithm.target_max=box", "algorithm.target_levels=1"):
        with pytest.raises(ConfigError, match=bad.split("=")[0]):
            validate_train(make_cfg(*BASE, "algorithm.target_max=grid", bad))


def test_target_levels_default_keeps_about_11_grid_actions_whatever_the_control_dimension():
    """``algorithm.target_levels=null`` (the default): the most levels ``L >= 2`` with
    ``L^m <= 11``, so the grid target costs about as much on planar's two inputs as on one;
    a value given is taken as it is."""
    from pirl_cli.config import grid_levels, train_settings

    assert [grid_levels(m, None) for m in (1, 2, 3, 4)] == [11, 3, 2, 2]
    assert grid_levels(2, 5) == 5
    for system, levels in (("interval", 11), ("planar", 3)):
        s = train_settings(make_cfg(f"system={system}", "algorithm=td3_pirl",
                                    "algorithm.target_max=grid"))
        assert s.target_levels == levels
    s = train_settings(make_cfg("system=planar", "algorithm=td3_pirl",
                                "algorithm.target_max=grid", "algorithm.target_levels=4"))
    assert s.target_levels == 4


def test_clip_targets_keeps_the_td3_target_value_in_0_1():
    """``algorithm.clip_targets`` for TD3-PIRL (issue 23: with the grid's max and the twins'
    mean the critic read 1.05-1.1 where the probability is 1): the target value, of the TD and
    the Bellman targets alike, is clipped to ``[0, 1]``, equal to the unclipped one inside; the
    option changes the training and a member is still its standalone run bit for bit."""
    opts = ("algorithm.target_max=grid", "algorithm.target_levels=3")
    tr = _run("num_seeds=2", "seed=4", *opts, "algorithm.clip_targets=true", episodes=6)
    assert tr.settings.clip_targets
    with torch.no_grad():
        g = torch.Generator().manual_seed(2)
        s2 = torch.rand(2, 40, 3, generator=g, dtype=tr.dtype)
        a2 = torch.rand(2, 40, 1, generator=g, dtype=tr.dtype) * 2 - 1
        # push the target critics up until about half of the values lie above 1
        tr.critic.layers(tr.theta_hat)[-1][1].add_(1.0 - tr.target_value(s2, a2).median())
        got = tr.target_value(s2, a2)
        object.__setattr__(tr.settings, "clip_targets", False)
        raw = tr.target_value(s2, a2)
    assert bool((raw > 1).any()) and bool((raw <= 1).any())
    assert torch.equal(got, raw.clamp(0.0, 1.0))

    def run(*overrides, episodes=30):  # critics that start above 1, where the clip bites
        tr = build_trainer(make_cfg(*BASE, *opts, *overrides))
        with torch.no_grad():
            for theta in (tr.theta, tr.theta_hat):
                tr.critic.layers(theta)[-1][1].add_(1.5)  # the output layer's bias
        while int(tr.episodes_done.min()) < episodes:
            tr.step(episodes)
        return tr

    ens = run("num_seeds=2", "seed=4", "algorithm.clip_targets=true")
    solo = run("num_seeds=1", "seed=5", "algorithm.clip_targets=true")
    plain = run("num_seeds=1", "seed=5", "algorithm.clip_targets=false")
    assert int(solo.updates.min()) > 0
    assert torch.equal(ens.theta.view(2, 2, -1)[:, 1], solo.theta.view(2, 1, -1)[:, 0])
    assert torch.equal(ens.phi[1], solo.phi[0])
    assert not torch.equal(plain.theta, solo.theta)


def test_pde_action_grid_imposes_the_pde_at_the_best_candidate_for_q1():
    """``algorithm.pde_action=grid`` (issue 23): the PDE's ``a*`` at each collocation point is,
    among the actor's control and the grid of the box, the one with the highest online ``Q_1``
    of the member (checked against a loop over the candidates); a member of such an ensemble is
    still its standalone run bit for bit, and the option changes the training."""
    grid_opts = (*PDE_TD3, "algorithm.pde_action=grid", "algorithm.target_levels=5")
    tr = _run("num_seeds=2", "seed=4", *grid_opts, episodes=6)
    assert tr.pde_grid and not tr.target_max_grid and tr.target_grid.shape == (5, 1)
    g = torch.Generator().manual_seed(1)
    s = torch.rand(2, 9, 3, generator=g, dtype=tr.dtype)
    pi = torch.rand(2, 9, 1, generator=g, dtype=tr.dtype) * 2 - 1
    with torch.no_grad():
        got = tr.pde_controls(s, pi)
        cands = [pi] + [tr.target_grid[j].expand(2, 9, 1) for j in range(5)]
        q1 = torch.stack([tr.critic(torch.cat((s, a), -1), tr.theta[:2])[..., 0]
                          for a in cands])  # [6, K, B]
        q_got = tr.critic(torch.cat((s, got), -1), tr.theta[:2])[..., 0]
    assert torch.allclose(q_got, q1.max(0).values, atol=1e-5, rtol=0)
    assert bool((q_got >= q1[0] - 1e-5).all())
    assert any(torch.equal(got[k, b], c[k, b]) for c in cands for k in range(2) for b in range(9))
    ens = _run("num_seeds=2", "seed=4", *grid_opts, *ODD_BATCHES)
    solo = _run("num_seeds=1", "seed=5", *grid_opts, *ODD_BATCHES)
    assert _same(ens.records[1], solo.records[0])
    assert torch.equal(ens.state()["target"]["theta"][1], solo.state()["target"]["theta"][0])
    plain = _run("num_seeds=1", "seed=5", *PDE_TD3, "algorithm.target_levels=5", *ODD_BATCHES)
    assert not torch.equal(plain.theta, solo.theta)


def test_bellman_rows_on_column_0_of_a_padded_critic_match_autograd():
    """The Bellman term of TD3-PIRL (issue 23) rides the workspace's boundary rows of a critic
    with a spare output column (``padded_outputs(1)``): its residual and gradient are those of
    column 0 only (autograd per member; masked points count 0 in the mean), and the spare
    column gets no gradient from it."""
    from pirl_cli.learn.losses import BellmanBlock

    K, nD, nP, nB, nBel = 2, 3, 4, 3, 5
    gens = [torch.Generator().manual_seed(k) for k in range(K)]
    net = EnsembleMLP(4, [7, 6], 2, "tanh", gens, dtype=DT)
    with torch.no_grad():
        net.theta.mul_(2.0)
    system = TwistedNoise()
    bt = _batch(K, nD, nP, nB)
    g = torch.Generator().manual_seed(9)
    s_bel = torch.rand(K, nBel, 4, generator=g, dtype=DT) * 2 - 1
    y_bel = torch.rand(K, nBel, 1, generator=g, dtype=DT)
    valid = torch.tensor([[True, True, False, True, True], [True, False, True, True, False]])
    lam, mu, wb = 0.7, 1.3, 0.9

    def fused():
        ws = JetWorkspace(net, nB + nBel, nP, nD, system.noise_dim, True)
        ws.s_BP.copy_(torch.cat((bt["s_B"], s_bel, torch.cat((bt["s_P"], bt["u_P"]), -1)), 1))
        theta = net.theta.detach()
        ws.greedy(theta)
        block = BellmanBlock(y_bel, valid, wb, columns=1)
        terms, grad = fused_terms_and_grad(
            ws, system, theta, ws.zg[-1][:, :nB + nBel], s_D=bt["s_D"],
            a_D=torch.zeros(K, nD, dtype=torch.long), y_D=bt["y_D"],
            s_P=ws.acts[0][:, ws.p0:ws.p1], a_P=torch.zeros(K, nP, dtype=torch.long),
            a_B=torch.zeros(K, nB, dtype=torch.long), target_B=bt["target_B"], lam=lam, mu=mu,
            u_P=bt["u_P"], bellman=block)
        return terms.clone(), grad.clone(), block.term.clone()

    terms, grad, bel = fused()
    # the reference: column 0 of the network; the PDE part as _reference computes it
    col0 = EnsembleMLP(4, [7, 6], 1, "tanh", gens, dtype=DT)
    with torch.no_grad():  # the same network without its spare column
        for (w1, b1), (w2, b2) in zip(col0.layers(), net.layers(), strict=True):
            w1.copy_(w2[..., :w1.shape[-1]])
            b1.copy_(b2[..., :b1.shape[-1]])
    ref_terms, _ = _reference(col0, system, bt, lam, mu)
    theta = net.theta
    q_bel = net(s_bel, theta)[..., 0]
    r = torch.where(valid, q_bel - y_bel[..., 0], torch.zeros_like(q_bel))
    ref_bel = (r * r).mean(-1)
    assert torch.allclose(bel, ref_bel.detach(), atol=1e-12, rtol=1e-10)
    assert float(ref_bel.detach().min()) > 1e-3
    assert torch.allclose(terms[:, :3], ref_terms.detach(), atol=1e-12, rtol=1e-10)
    # the gradient of the whole loss: autograd of the same total on the padded network
    total = 0.0
    for k in range(K):
        th = theta[k:k + 1]

        def q(inp, th=th):
            return net(inp.view(1, 1, -1), th)[0, 0, 0]

        total = total + ((torch.stack([q(s) for s in bt["s_D"][k]]) - bt["y_D"][k]) ** 2).mean()
        total = total + mu * ((torch.stack([q(s) for s in bt["s_B"][k]])
                               - bt["target_B"][k]) ** 2).mean()
        res = []
        for s, u in zip(bt["s_P"][k], bt["u_P"][k], strict=True):
            f = lambda sx, u=u, q=q: q(torch.cat((sx, u)))  # noqa: E731
            J, H = jacfwd(f)(s), hessian(f)(s)
            x = s[1:][None]
            v = torch.cat((-torch.ones(1, dtype=DT), system.drift(x, u[None])[0]))
            sig = torch.cat((torch.zeros(1, system.noise_dim, dtype=DT),
                             system.diffusion(x, u[None])[0]), 0)
            res.append(J @ v + 0.5 * torch.einsum("dj,de,ej->", sig, H, sig))
        total = total + lam * (torch.stack(res) ** 2).mean() + wb * ref_bel[k]
    (ref_grad,) = torch.autograd.grad(total, theta)
    assert torch.allclose(grad, ref_grad, atol=1e-10 * ref_grad.abs().max(), rtol=0)
    # the spare column's output weights and bias get nothing from any term
    w_out, b_out = net.layers(grad)[-1]
    assert float(w_out[..., 1].abs().max()) == 0.0 and float(b_out[..., 1].abs().max()) == 0.0


def test_td3_with_the_bellman_term_trains_logs_it_and_keeps_members_standalone():
    """``algorithm=td3_pirl algorithm.physics=bellman`` (issue 23): no PDE term, a positive
    Bellman term in the metrics, a member equal to its standalone run, and ``both`` keeps the
    PDE term beside it."""
    bel = ("algorithm.physics=bellman", "algorithm.batch_bellman=4")
    ens = _run("num_seeds=2", "seed=4", *bel, *ODD_BATCHES)
    solo = _run("num_seeds=1", "seed=5", *bel, *ODD_BATCHES)
    assert _same(ens.records[1], solo.records[0])
    assert torch.equal(ens.state()["target"]["theta"][1], solo.state()["target"]["theta"][0])
    assert not ens.with_pde and ens.nBel == 4
    col = {c: METRIC_COLUMNS.index(c) for c in ("loss_pde", "loss_bellman", "loss_total")}
    trained = [r for r in ens.records[0] if r[col["loss_total"]] > 0]
    assert trained and all(r[col["loss_pde"]] == 0 and r[col["loss_bellman"]] > 0
                           for r in trained)
    both = _run("num_seeds=1", "seed=5", "algorithm.physics=both", "algorithm.batch_bellman=4",
                *ODD_BATCHES)
    assert both.with_pde and both.with_bellman
    trained = [r for r in both.records[0] if r[col["loss_total"]] > 0]
    assert trained and all(r[col["loss_pde"]] > 0 and r[col["loss_bellman"]] > 0
                           for r in trained)


def test_vote_rules_pick_the_medoid_or_the_median_of_the_members_controls():
    """``ensemble_rank=medoid|median`` (no critic forward): the medoid is one of the members'
    controls, the least summed distance in box units, its 1-D even-K tie going to the one
    nearer the mean; the median is per input (the middle two's mean for even K); neither
    depends on the members' order except through exact ties."""
    from pirl_cli.jobs.ensemble_rules import vote

    half = torch.tensor([1.0])
    pis = torch.tensor([[0.0], [1.0], [0.1]])[:, None, :]  # K = 3, one state
    assert vote(pis, half, "medoid").item() == pytest.approx(0.1)
    assert vote(pis, half, "median").item() == pytest.approx(0.1)
    # K = 4: 0.1 and 0.2 tie in the summed distance (1.3 each); 0.2 is nearer the mean 0.325
    pis = torch.tensor([[0.0], [0.2], [1.0], [0.1]])[:, None, :]
    for perm in ([0, 1, 2, 3], [3, 2, 1, 0], [2, 0, 3, 1]):
        p = pis[perm]
        assert vote(p, half, "medoid").item() == pytest.approx(0.2)
        assert vote(p, half, "median").item() == pytest.approx(0.15)
    # two inputs on a box of half-widths 1 and 10: distances in units of each range
    half2 = torch.tensor([1.0, 10.0])
    pis = torch.tensor([[[0.0, 0.0]], [[0.3, 0.0]], [[0.0, 3.0]], [[0.0, 1.0]]])
    # in box units (0, 0), (0.3, 0), (0, 0.3), (0, 0.1): summed distances 0.7, 1.02, 0.92,
    # 0.62, so (0, 0.1), the control (0, 1), is the medoid
    assert vote(pis, half2, "medoid")[0].tolist() == [0.0, 1.0]
    # the box's units decide: (0, 2) in box units, (0.3, 1) in raw distances
    pis = torch.tensor([[0.0, 0.0], [0.0, 2.0], [0.0, 4.0], [0.3, 1.0], [-0.3, 1.0]])[:, None]
    assert vote(pis, half2, "medoid")[0].tolist() == [0.0, 2.0]
    assert vote(pis, torch.ones(2), "medoid")[0].tolist() == pytest.approx([0.3, 1.0])
    assert vote(pis, half2, "median")[0].tolist() == [0.0, 1.0]  # per input: 0 and 1
    # batched: each state its own vote, the same as one state at a time
    g = torch.Generator().manual_seed(3)
    pis = torch.rand(8, 50, 2, generator=g) * 2 - 1
    for rule in ("medoid", "median"):
        u = vote(pis, half2, rule)
        for b in (0, 17, 49):
            assert torch.equal(u[b], vote(pis[:, b:b + 1], half2, rule)[0])
    u = vote(pis, half2, "medoid")
    assert bool((u[None] == pis).all(-1).any(0).all())  # always a member's own control


def test_vote_rules_in_the_ensemble_policy_read_no_critic(tmp_path, monkeypatch):
    """A TD3 ensemble under a vote acts on its actors alone (the critic is never called for its
    controls), and evaluate records the rule."""
    import h5py

    from pirl_cli.jobs.ensemble_rules import vote
    from pirl_cli.jobs.evaluate import evaluate_checkpoint

    train(make_cfg(*BASE, "num_seeds=4", "episodes=12"), tmp_path / "r")
    ckpt = tmp_path / "r" / "checkpoint.h5"
    critic = Critic.load(ckpt)
    x = torch.rand(300, 2, dtype=DT, generator=torch.Generator().manual_seed(5)) * 4 - 2
    for rule in ("medoid", "median"):
        critic.ensemble_rank = rule
        want = vote(critic.actions(0.7, x), critic.half, rule)

        def refuse(*_a, **_k):
            raise AssertionError("the critic was called")

        monkeypatch.setattr(critic.critic, "forward", refuse)
        u = critic.policy("ensemble", "exact")(torch.full((300,), 7), x)
        assert torch.equal(u, want.to(u.dtype))
        monkeypatch.undo()
    for rule in ("medoid", "median"):
        evaluate_checkpoint(ckpt, ensemble_rank=rule, paths=5, paths_policy=1, exact=False)
        with h5py.File(ckpt.with_name("evaluation.h5")) as f:
            assert f.attrs["ensemble_rank"] == rule
