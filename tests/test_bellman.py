"""The chain's Bellman term (issue 20 item 1, docs/design.md §9.4): the quadrature rules against
Gaussian moments, the expectation operator against the exact DP on 1-D systems (the DP's own
``V_{n-1}`` in place of ``Q'`` must give the DP's ``q_n``), the fused gradient against autograd,
and a ``physics=bellman`` run's promises: its config key, member = standalone run bit for bit,
resume = straight run, and the default (``pde``) untouched."""

from __future__ import annotations

import itertools
import math
from pathlib import Path

import pytest
import torch
from conftest import make_cfg
from omegaconf import OmegaConf
from test_ensemble import SCHEDULES as ENSEMBLE_SCHEDULES
from test_ensemble import _run as _ensemble_run
from test_ensemble import _same_records

from pirl_cli.config import train_settings
from pirl_cli.errors import ConfigError
from pirl_cli.learn import bellman as bl
from pirl_cli.learn.losses import BellmanBlock, fused_terms_and_grad, reference_loss_terms
from pirl_cli.learn.model import EnsembleMLP
from pirl_cli.learn.workspace import JetWorkspace
from pirl_cli.storage import METRIC_COLUMNS
from pirl_cli.systems.build import build_system
from pirl_cli.truth import dp

CONF = Path(__file__).resolve().parent.parent / "conf" / "system"
DT = torch.float64
LOOKAHEAD = False  # the interpolant the DP itself integrates (its lookahead differs by ~1e-3)


def _system(name: str, **overrides):
    cfg = OmegaConf.load(CONF / f"{name}.yaml")
    for k, v in overrides.items():
        cfg[k] = v
    return build_system(cfg)


def _gauss_moment(powers) -> float:
    """``E[prod_i xi_i^k_i]`` for ``xi ~ N(0, I)``: ``prod (k_i - 1)!!`` (0 for an odd power)."""
    out = 1.0
    for k in powers:
        if k % 2:
            return 0.0
        out *= math.prod(range(k - 1, 0, -2))
    return out


def _rule_moment(rule: bl.Rule, powers) -> float:
    terms = torch.ones(rule.size, dtype=DT)
    for i, k in enumerate(powers):
        terms = terms * rule.nodes[:, i] ** k
    return float((rule.weights * terms).sum())


@pytest.mark.parametrize("w", [1, 2, 3, 4])
def test_rules_are_exact_to_their_degree_and_not_beyond(w):
    """Each rule integrates every monomial of its degree exactly (Gaussian moments), and a
    monomial of the next even degree not: the stated degree is the rule's."""
    cases = [(bl.gauss_hermite(3, w), 5, "per-axis"), (bl.cubature3(w), 3, "total"),
             (bl.cubature5(w), 5, "total")]
    for rule, degree, kind in cases:
        assert abs(float(rule.weights.sum()) - 1.0) < 1e-13
        for powers in itertools.product(range(degree + 1), repeat=w):
            if kind == "total" and sum(powers) > degree:
                continue
            assert abs(_rule_moment(rule, powers) - _gauss_moment(powers)) < 1e-11, \
                (rule.name, powers)
        beyond = [p for p in itertools.product(range(degree + 2), repeat=w)
                  if sum(p) == degree + 1 and (kind == "total" or max(p) == degree + 1)]
        assert max(abs(_rule_moment(rule, p) - _gauss_moment(p)) for p in beyond) > 1e-3, \
            rule.name
    assert bl.cubature3(w).size == 2 * w and bl.cubature5(w).size == 2 * w * w + 1
    assert bl.gauss_hermite(4, w).size == 4 ** w


def _operator_errors(name: str, n: int, qs, face: bool, **overrides):
    """``|expected_next - q_values|`` (max, rms) over a fine grid of ``C \\ T`` in
    ``Omega_P``, every action, with the DP's ``V_{n-1}`` as the network, for ``q`` nodes in
    ``qs`` (face: the truncated-normal rule across the face; plain: Gauss--Hermite)."""
    system = _system(name, **overrides)
    sol = dp.solve(system, n)
    lo, hi = system.omega_P.tolist()[0]
    x = torch.linspace(lo, hi, 181, dtype=DT)[:, None]
    x = x[system.is_safe(x) & ~system.in_target(x)]
    ref = sol.q_values(n, x)

    def v_next(m, y):
        return sol.value(n - 1, y.reshape(-1, 1), lookahead=LOOKAHEAD).reshape(m.shape)

    out = []
    for q in qs:
        rule = bl.make_rule("gauss_hermite", q, 0 if face else 1)
        y = bl.expected_next(system, torch.full((1, x.shape[0]), n), x[None], rule, v_next,
                             face, normal_nodes=q)[0]
        err = (y - ref).abs()
        out.append((float(err.max()), float(err.pow(2).mean().sqrt())))
    return out


@pytest.mark.parametrize("q", [1, 3, 5])
def test_truncated_normal_rule_and_its_table(q):
    """The reference rule for ``zeta ~ N(0, 1) | zeta > a`` integrates the conditional law's
    closed-form moments (mean ``phi(a) / Q(a)``, second moment ``1 + a phi(a) / Q(a)``, ``Q = 1 -
    Phi``) up to degree ``2q - 1``, and the table training reads (linear interpolation in ``a``)
    is within 1e-7 of it everywhere in and beyond the tabulated range (clamped alike)."""
    a = torch.cat((torch.linspace(-12.0, 9.0, 4001, dtype=DT),
                   torch.rand(3000, generator=torch.Generator().manual_seed(q), dtype=DT) * 16
                   - 9.0))
    nodes, weights = bl.truncated_normal_rule(a, q)
    torch.testing.assert_close(weights.sum(-1), torch.ones_like(a), rtol=0, atol=1e-12)
    inside = (a > -9.0) & (a < 5.0)  # moments well conditioned (Q(a) > 2e-7), unclamped
    ac = a[inside]
    phi = torch.exp(-0.5 * ac * ac) / math.sqrt(2 * math.pi)
    ratio = phi / torch.special.ndtr(-ac)
    m1 = (weights * nodes).sum(-1)[inside]
    torch.testing.assert_close(m1, ratio, rtol=0, atol=1e-8)
    if q > 1:
        m2 = (weights * nodes ** 2).sum(-1)[inside]
        torch.testing.assert_close(m2, 1.0 + ac * ratio, rtol=0, atol=1e-7)
    tn, tw = bl.tabulated_truncated_normal_rule(a, q)
    assert tn.shape == nodes.shape and tw.dtype == DT
    assert float((tn - nodes).abs().max()) < 1e-7 and float((tw - weights).abs().max()) < 1e-7
    torch.testing.assert_close(tw.sum(-1), torch.ones_like(a), rtol=0, atol=1e-12)
    fn, _ = bl.tabulated_truncated_normal_rule(a.float(), q)
    assert fn.dtype == torch.float32


@pytest.mark.parametrize("name", ["interval", "reach1d"])
def test_terminal_step_is_exact_with_the_face_rule(name):
    """One step to go: the target is the probability of landing in C (safety) or in T
    (reach-avoid), which the nearest-face rule gives exactly for these half-line faces, at any
    node count; the plain rule integrates the jump and is off by far more."""
    face = _operator_errors(name, 1, (1, 2, 5, 16), True)
    plain = _operator_errors(name, 1, (16,), False)
    for mx, _ in face:
        assert mx < 2e-4  # the DP's own error (exact scheme, cubic lookup): ~1e-4
    assert plain[0][0] > 0.05


@pytest.mark.parametrize("name", ["interval", "reach1d"])
@pytest.mark.parametrize("n", [3, 10])
def test_operator_converges_to_the_dp_in_the_number_of_nodes(name, n):
    """Several steps to go: the error against the DP's q_n falls with every node added across
    the face (measured, rms: interval n=3 2.9e-2, 2.7e-3, 4.7e-4, 1.2e-4, 2.3e-5 at q = 1, 2, 3,
    4, 8; the DP's own level is ~1e-5), and the face rule beats the plain Gauss--Hermite rule
    of as many nodes, by orders of magnitude from q = 2 on (plain at q = 8: rms 2.9e-2)."""
    qs = (1, 2, 3, 4, 8)
    face = _operator_errors(name, n, qs, True)
    plain = _operator_errors(name, n, qs, False)
    rms = [r for _, r in face]
    assert all(b < a for a, b in zip(rms, rms[1:], strict=False)), rms
    assert rms[-1] < 1e-4 and face[-1][0] < 5e-4
    for q, (fm, fr), (pm, pr) in zip(qs, face, plain, strict=True):
        assert fr < (0.2 if q > 1 else 1.0) * pr and fm < pm, q


def test_targets_at_no_step_left_and_the_mask():
    """``n = 0``: the terminal value (safety 1); points outside C get no residual."""
    system = _system("interval")
    x = torch.tensor([[[0.0], [0.5], [1.5]]], dtype=DT)
    steps = torch.tensor([[0, 3, 2]])
    y, valid = bl.bellman_targets(system, steps, x, bl.make_rule("gauss_hermite", 5, 0),
                                  lambda m, z: torch.full(m.shape, 0.5, dtype=DT))
    assert valid.tolist() == [[True, True, False]]
    assert torch.equal(y[0, 0], torch.ones(system.num_actions, dtype=DT))
    assert bool((y[0, 1] > 0.45).all()) and bool((y[0, 1] < 0.5).all())  # 0.5 P[stay]


def test_points_lie_on_the_time_grid():
    system = _system("interval")
    u = torch.rand(4000, 2, generator=torch.Generator().manual_seed(0), dtype=DT)
    steps, s = bl.bellman_points(system, 20, u)
    assert int(steps.min()) == 0 and int(steps.max()) == 20
    assert torch.equal(s[:, 0], steps.to(DT) * system.dt)
    counts = torch.bincount(steps, minlength=21).double()
    assert float((counts - 4000 / 21).abs().max()) < 5 * math.sqrt(4000 / 21)


# --- the fused gradient -----------------------------------------------------------------------
@pytest.mark.parametrize("boundary_all", [True, False])
@pytest.mark.parametrize("with_pde", [True, False])
def test_fused_bellman_gradient_matches_autograd(boundary_all, with_pde):
    """The Bellman rows ride along the boundary rows of the fused pass: terms and gradient
    equal autograd's of ``data + lam pde + mu boundary + weight bellman``."""
    system = _system("beard")
    system.actions = system.actions.to(DT)
    K, nD, nP, nB, nBel, A = 2, 5, 6, 4, 7, system.num_actions
    gens = [torch.Generator().manual_seed(k) for k in range(K)]
    net = EnsembleMLP(3, [7, 6], A, "tanh", gens, dtype=DT)
    g = torch.Generator().manual_seed(3)
    r = lambda *s: torch.rand(*s, generator=g, dtype=DT) * 2 - 1  # noqa: E731
    ri = lambda n: torch.randint(0, A, (K, n), generator=g)  # noqa: E731
    bt = {"s_D": r(K, nD, 3), "a_D": ri(nD), "y_D": r(K, nD), "s_P": r(K, nP, 3),
          "a_P": ri(nP), "s_B": r(K, nB, 3), "a_B": None if boundary_all else ri(nB),
          "target_B": r(K, nB)}
    s_bel, y_bel = r(K, nBel, 3), r(K, nBel, A)
    valid = torch.rand(K, nBel, generator=g) > 0.3
    lam, mu, wb = (0.3 if with_pde else 0.0), 0.8, 0.7
    ws = JetWorkspace(net, nB + nBel, nP, nD, system.noise_dim, with_pde)
    rows = [bt["s_B"], s_bel] + ([bt["s_P"]] if with_pde else [])
    ws.s_BP.copy_(torch.cat(rows, 1))
    ws.s_env.zero_()
    theta = net.theta.detach()
    q_g = ws.greedy(theta)
    block = BellmanBlock(y_bel, valid, wb)
    terms, grad = fused_terms_and_grad(
        ws, system, theta, q_g[:, :nB + nBel], s_D=bt["s_D"], a_D=bt["a_D"], y_D=bt["y_D"],
        s_P=bt["s_P"] if with_pde else None, a_P=bt["a_P"] if with_pde else None,
        a_B=bt["a_B"], target_B=bt["target_B"], lam=lam, mu=mu, bellman=block)
    ref = reference_loss_terms(net, system, **bt, with_pde=with_pde)
    res = torch.where(valid.unsqueeze(-1), net(s_bel) - y_bel, torch.zeros_like(y_bel))
    bel = (res**2).mean(dim=(-1, -2))
    total = ref["data"] + lam * ref["pde"] + mu * ref["boundary"] + wb * bel
    (g_ref,) = torch.autograd.grad(total.sum(), net.theta, retain_graph=True)
    torch.testing.assert_close(block.term, bel.detach(), rtol=1e-12, atol=1e-14)
    torch.testing.assert_close(terms[:, 3], total.detach(), rtol=1e-12, atol=1e-14)
    torch.testing.assert_close(terms[:, 2], ref["boundary"].detach(), rtol=1e-12, atol=1e-14)
    torch.testing.assert_close(grad, g_ref, rtol=1e-10, atol=1e-12)
    # the Bellman rows do contribute: without them the gradient differs
    (g_no,) = torch.autograd.grad((total - wb * bel).sum(), net.theta)
    assert float((g_no - g_ref).abs().max()) > 1e-4


# --- runs -------------------------------------------------------------------------------------
EPISODES = 30
# test_ensemble's schedules (past learning_starts, epsilon's floor, part of the cosine decay),
# with a small Bellman term
BELLMAN = ("algorithm.batch_bellman=8", "algorithm.bellman_nodes=3")
SCHEDULES = (*ENSEMBLE_SCHEDULES, *BELLMAN)


def _run(episodes: int, *overrides: str):
    return _ensemble_run(episodes, *BELLMAN, *overrides)


@pytest.mark.parametrize("physics", ["bellman", "both"])
def test_member_equals_standalone_run_bit_for_bit(physics):
    extra = (f"algorithm.physics={physics}",)
    ens = _run(EPISODES, *extra, "num_seeds=3", "seed=5")
    assert int(ens.updates.min()) > 0 and float(ens.bellman_sum.min()) > 0
    for k in (0, 2):
        solo = _run(EPISODES, *extra, "num_seeds=1", f"seed={5 + k}")
        assert _same_records(ens.records[k], solo.records[0])
        assert torch.equal(ens.theta[k], solo.theta[0])
        assert torch.equal(ens.theta_hat[k], solo.theta_hat[0])
        assert torch.equal(ens.opt.m[k], solo.opt.m[0])
        assert torch.equal(ens.bellman_sum[k], solo.bellman_sum[0])
    assert not _same_records(ens.records[0], ens.records[1])


def test_bellman_changes_the_run_and_pde_ignores_the_bellman_keys():
    """``physics=bellman`` is a different run; with ``physics=pde`` (the default) the Bellman
    keys are inert: the same numbers as a run that never names them."""
    base = _run(10, "num_seeds=1")
    inert = _run(10, "num_seeds=1", "algorithm.bellman_weight=5", "algorithm.batch_bellman=3",
                 "algorithm.bellman_rule=cubature5")
    assert torch.equal(base.theta, inert.theta) and base.records == inert.records
    bel = _run(10, "num_seeds=1", "algorithm.physics=bellman")
    assert not torch.equal(base.theta, bel.theta)
    # the weighted term is in the total: total = data + lam pde + mu boundary + w bellman
    rec = [r for r in bel.records[0] if r[-1] > 0]
    col = {c: METRIC_COLUMNS.index(c) for c in METRIC_COLUMNS}
    assert all(r[col["loss_total"]] > r[col["loss_data"]] + r[col["loss_boundary"]]
               for r in rec)
    # the raw Bellman term is its own column (issue 20): total = data + mu boundary + w bellman
    # (lam pde = 0 without the PDE term), summed per update then averaged
    for r in rec:
        assert r[col["loss_bellman"]] > 0 and r[col["loss_pde"]] == 0
        assert r[col["loss_total"]] == pytest.approx(
            r[col["loss_data"]] + r[col["loss_boundary"]] + r[col["loss_bellman"]], rel=1e-5)


def test_resume_of_a_bellman_run_equals_the_straight_run(tmp_path):
    from pirl_cli.jobs.train import train

    ov = ["progress=false", "checkpoint_every=1000", *SCHEDULES, "algorithm.physics=bellman",
          "num_seeds=2"]
    train(make_cfg(*ov, "episodes=12"), tmp_path / "first", overrides=ov)
    ck = tmp_path / "first" / "checkpoint.h5"
    rov = [f"resume={ck}", "episodes=24"]
    train(make_cfg(*rov), tmp_path / "resumed", overrides=rov)
    train(make_cfg(*ov, "episodes=24"), tmp_path / "straight", overrides=ov)
    import h5py
    import numpy as np

    with h5py.File(tmp_path / "resumed" / "checkpoint.h5") as a, \
            h5py.File(tmp_path / "straight" / "checkpoint.h5") as b:
        for key in ("weights/layer0/W", "weights/layer2/b", "target/theta", "optim/m"):
            np.testing.assert_array_equal(a[key][()], b[key][()], err_msg=key)
        assert "physics: bellman" in str(a.attrs["config"])
    with h5py.File(tmp_path / "resumed" / "metrics.h5") as a, \
            h5py.File(tmp_path / "straight" / "metrics.h5") as b:
        for c in b["episodes"]:
            np.testing.assert_array_equal(a["episodes"][c][()], b["episodes"][c][()], err_msg=c)


def test_controls_per_point_are_the_finite_actions_operator():
    """``controls [K, B, A, m]`` (an actor-critic's controls from its box) give the operator
    of the system's finite actions bit for bit when they are those actions, and one control
    per point picks its column."""
    system = _system("interval", control_noise=0.5)
    g = torch.Generator().manual_seed(2)
    x = torch.rand(2, 6, 1, generator=g, dtype=DT) * 1.8 - 0.9
    steps = torch.tensor([[0, 1, 2, 3, 4, 5]] * 2)
    rule = bl.make_rule("gauss_hermite", 5, 0)

    def v(m, z):
        return 0.3 + 0.5 * torch.cos(z[..., 0]) + 0.01 * m.to(DT)

    acts = system.actions.to(DT)
    want, valid = bl.bellman_targets(system, steps, x, rule, v)
    ctl = acts[None, None].expand(2, 6, *acts.shape)
    got, valid2 = bl.bellman_targets(system, steps, x, rule, v, controls=ctl)
    assert torch.equal(got, want) and torch.equal(valid, valid2)
    one, _ = bl.bellman_targets(system, steps, x, rule, v, controls=ctl[:, :, 3:4])
    assert torch.equal(one[..., 0], want[..., 3])


def test_config_defaults_and_bad_values():
    s = train_settings(make_cfg())
    assert s.physics == "pde"
    assert train_settings(make_cfg("algorithm.physics=both")).physics == "both"
    for bad in ("algorithm.physics=pinn", "algorithm.bellman_rule=ut", "algorithm.bellman_nodes=0",
                "algorithm.bellman_weight=-1", "algorithm.bellman_network=slow"):
        with pytest.raises(ConfigError, match=bad.split("=")[0].replace(".", r"\.")):
            train_settings(make_cfg("algorithm.physics=bellman", bad))
    # TD3-PIRL takes the Bellman term too (issue 23), on uniform collocation points only
    assert train_settings(make_cfg("algorithm=td3_pirl", "algorithm.physics=bellman")
                          ).physics == "bellman"
    with pytest.raises(ConfigError, match="algorithm.collocation"):
        train_settings(make_cfg("algorithm=td3_pirl", "algorithm.physics=bellman",
                                "algorithm.collocation=replay"))


def test_a_checkpoint_without_the_physics_keys_resumes_as_pde(tmp_path):
    """A checkpoint written before ``algorithm.physics`` existed resumes with the schema's
    default ``pde`` (config.with_defaults) and continues exactly as an unedited one."""
    import h5py
    import numpy as np

    from pirl_cli.jobs.train import train

    ov = ["progress=false", "episodes=3", "tau_D=0.5", "algorithm.learning_starts=8"]
    train(make_cfg(*ov), tmp_path / "a", overrides=ov)
    ckpt = tmp_path / "a" / "checkpoint.h5"
    edited = tmp_path / "edited.h5"
    edited.write_bytes(ckpt.read_bytes())
    keys = ("physics", "bellman_weight", "batch_bellman", "bellman_rule", "bellman_nodes",
            "bellman_network")
    with h5py.File(edited, "r+") as f:
        c = OmegaConf.create(str(f.attrs["config"]))
        assert c.algorithm.physics == "pde"
        for key in keys:
            del c.algorithm[key]
        f.attrs["config"] = OmegaConf.to_yaml(c)
    for src, out in ((ckpt, "b"), (edited, "c")):
        rov = [f"resume={src}", "episodes=5"]
        train(make_cfg(*rov), tmp_path / out, overrides=rov)
    with h5py.File(tmp_path / "b" / "checkpoint.h5") as b, \
            h5py.File(tmp_path / "c" / "checkpoint.h5") as c:
        np.testing.assert_array_equal(b["target/theta"][()], c["target/theta"][()])
        assert "physics: pde" in str(c.attrs["config"])


def test_clipped_targets():
    """``algorithm.clip_targets``: the bootstrapped value of the TD target is clipped to [0, 1]
    (terminal transitions keep their reward); a run with it is another run (its Bellman and TD
    targets see the clipped values), a member still equals its standalone run (TD3-PIRL's:
    tests/test_td3.py)."""
    from pirl_cli.learn.losses import td_target

    q_next = torch.tensor([[[1.4, 0.2], [-0.3, -0.1], [0.5, 0.7], [2.0, 3.0]]])
    reward = torch.tensor([[0.0, 0.0, 0.0, 1.0]])
    done = torch.tensor([[False, False, False, True]])
    assert td_target(q_next, reward, done).tolist() == [[pytest.approx(1.4), pytest.approx(-0.1),
                                                         pytest.approx(0.7), 1.0]]
    assert td_target(q_next, reward, done, clip=True).tolist() == [[1.0, 0.0,
                                                                    pytest.approx(0.7), 1.0]]
    from test_ensemble import _trainer

    def run(*overrides):  # networks that start above 1 everywhere, where the clip bites
        tr = _trainer(*BELLMAN, "algorithm.physics=bellman", *overrides)
        with torch.no_grad():
            for theta in (tr.theta, tr.theta_hat):
                tr.model.layers(theta)[-1][1].add_(1.5)  # the output layer's bias
        while int(tr.episodes_done.min()) < EPISODES:
            tr.step(EPISODES)
        return tr

    plain = run("num_seeds=1", "seed=5")
    ens = run("algorithm.clip_targets=true", "num_seeds=2", "seed=4")
    solo = run("algorithm.clip_targets=true", "num_seeds=1", "seed=5")
    assert torch.equal(ens.theta[1], solo.theta[0]) and _same_records(ens.records[1],
                                                                      solo.records[0])
    assert not torch.equal(plain.theta, solo.theta)
