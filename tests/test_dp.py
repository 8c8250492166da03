"""Exact DP reference on beard and small test systems: closed forms, consistency with Monte
Carlo, convergence, storage. (The other shipped systems, reach-avoid, periodic coordinates and
curved sets: tests/test_dp_systems.py.)"""

from __future__ import annotations

import math
import os

import numpy as np
import pytest
import torch
from scipy.integrate import solve_ivp
from scipy.special import ndtr

from pirl_cli.systems import Beard
from pirl_cli.systems.base import System
from pirl_cli.truth import dp
from pirl_cli.truth import montecarlo as mc

N = 20  # tau = 2 with dt = 0.1
SQRT_2PI = math.sqrt(2 * math.pi)


class BM(System):
    """Driftless test system in ``d`` dims: ``sigma = M`` constant, ``C = {|x_i| < 1, i in faces}``.

    One action (no control), so the safety probability is that of the uncontrolled chain.
    """

    control_dim = 1

    def __init__(self, d, M, faces, dt=0.1):
        self.state_dim = d
        self.noise_dim = len(M[0])
        self.faces = tuple(faces)
        box = [(-1.0, 1.0)] * d
        face_box = [(-1.0, 1.0)] * (d - 1) + [(1.0, 1.0)]
        super().__init__(f"bm{d}", dt, (0.0,), box, box, [face_box])
        self.M = torch.tensor(M, dtype=torch.float64)

    def drift(self, x, u):
        return torch.zeros_like(x)

    def diffusion(self, x, u):
        return self.M.to(x.dtype).expand(*x.shape[:-1], *self.M.shape)

    def signed_distance(self, x):
        return torch.stack([1.0 - x[..., i].abs() for i in self.faces], -1).min(-1).values

    def describe(self):
        return {**super().describe(), "M": self.M.tolist(), "faces": list(self.faces)}


class Disc(Beard):
    """Beard with a round safe set: bounding box [-1, 1]^2, the disc a curved part."""

    def signed_distance(self, x):
        return 1.0 - x.norm(dim=-1)


@pytest.fixture(scope="module")
def beard():
    return Beard()


@pytest.fixture(scope="module")
def sol20(beard):
    return dp.solve(beard, N)  # the default resolution


def _phi_derivative_max(k: int) -> float:
    """``max_t |phi^(k)(t)|`` for the standard normal pdf (k = 1, 3), on a fine grid."""
    t = np.linspace(-8, 8, 200001)
    he = {1: -t, 3: -(t**3 - 3 * t)}[k]
    return float(np.max(np.abs(he * np.exp(-t * t / 2) / math.sqrt(2 * math.pi))))


def _lagrange_bound(sol, axis):
    """Cubic Lagrange error on the z grid of ``axis``: ``9/384 h_z^4 max|S''''|``.

    ``|S''''| <= TV(V) max|phi'''| / s^4`` with total variation ``TV <= 2`` along a line.
    """
    hz = sol.settings["z_grid"][axis][1]
    s = sol.settings["noise_std"][axis]
    return 9 / 384 * hz**4 * 2 * _phi_derivative_max(3) / s**4


def _v1_closed_form(system, x, means):
    """``1[x in C] max_a P(x2' in (-1, 1))``, ``x2' ~ N(m2(x, a), dt sigma^2)``."""
    sd = math.sqrt(system.dt) * system.sigma
    best = np.zeros(len(x))
    for a in range(system.num_actions):
        m = means(x, float(system.actions[a, 0]))
        best = np.maximum(best, ndtr((1 - m) / sd) - ndtr((-1 - m) / sd))
    return best * (np.abs(x[:, 1]) < 1)


@pytest.mark.parametrize("lo_face,hi_face", [(True, True), (False, False), (True, False)])
def test_hat_expectations_match_quadrature(lo_face, hi_face):
    # E[I(Y)], I the piecewise-linear interpolant of random node values (0 beyond a face,
    # constant beyond an open end), against adaptive quadrature of the same integrand
    from scipy.integrate import quad

    rng = np.random.default_rng(0)
    nodes = np.sort(np.concatenate([[-1.0, 1.0], rng.uniform(-1, 1, 9)]))
    vals = rng.uniform(0, 1, nodes.size)

    def interp(y):
        if (lo_face and y <= nodes[0]) or (hi_face and y >= nodes[-1]):
            return 0.0
        return float(np.interp(y, nodes, vals))

    s = 0.13
    means = np.array([-1.3, -1.0, -0.97, -0.2, 0.0, 0.55, 0.99, 1.2])
    W = dp.hat_expectations(torch.from_numpy(nodes), torch.from_numpy(means), s, lo_face, hi_face)
    got = W.numpy() @ vals
    for m, g in zip(means, got, strict=True):
        pts = sorted(set(nodes.tolist()))

        def dens(y, m=m):
            return interp(y) * math.exp(-0.5 * ((y - m) / s) ** 2) / (s * math.sqrt(2 * math.pi))

        inner = quad(dens, nodes[0], nodes[-1], points=pts, limit=200, epsabs=1e-13)[0]
        left = 0.0 if lo_face else vals[0] * ndtr((nodes[0] - m) / s)
        right = 0.0 if hi_face else vals[-1] * ndtr((m - nodes[-1]) / s)
        assert g == pytest.approx(inner + left + right, abs=1e-12)
    assert np.all(W.numpy() >= -1e-15)


def test_periodic_hat_expectations_wrap_the_gaussian():
    # E[I(Y)] for the periodic interpolant of random node values on [-pi, pi), Y ~ N(m, s^2)
    # on the line (so the Gaussian wraps), against quadrature of the unrolled integrand
    from scipy.integrate import quad

    rng = np.random.default_rng(1)
    K = 12
    nodes = -math.pi + 2 * math.pi * np.arange(K) / K
    vals = rng.uniform(0, 1, K)

    def interp(y):
        y = (y + math.pi) % (2 * math.pi) - math.pi
        return float(np.interp(y, np.append(nodes, math.pi), np.append(vals, vals[0])))

    for s in (0.3, 2.5):  # 2.5: several turns of the circle
        means = np.array([-math.pi, -3.1, 0.0, 3.1, 3.14, 7.0])
        W = dp.periodic_hat_expectations(K, torch.from_numpy(means), s)
        assert np.allclose(W.sum(1).numpy(), 1.0, atol=1e-14)
        got = W.numpy() @ vals
        for m, g in zip(means, got, strict=True):
            def dens(y, m=m, s=s):
                return interp(y) * math.exp(-0.5 * ((y - m) / s) ** 2) / (s * SQRT_2PI)
            pts = [p for j in range(-8, 9) for p in nodes + 2 * math.pi * j
                   if abs(p - m) < 9 * s]
            ref = quad(dens, m - 9 * s, m + 9 * s, points=sorted(pts), limit=800,
                       epsabs=1e-13)[0]
            assert g == pytest.approx(ref, abs=1e-10)


def test_safe_box(beard):
    assert dp.safe_box(beard) == [[-math.inf, math.inf], [-1.0, 1.0]]
    bm = BM(3, np.eye(3).tolist(), faces=(1, 2))
    assert dp.safe_box(bm) == [[-math.inf, math.inf], [-1.0, 1.0], [-1.0, 1.0]]
    # a disc: its bounding box, the rest a curved part (dual-cell fractions)
    disc = Disc()
    assert dp.safe_box(disc) == [[-1.0, 1.0], [-1.0, 1.0]]
    st = dp.resolve(disc, 2, resolution=[41, 41])
    assert st["curved"]["method"] == "dual-cell fractions"
    assert "curved" not in dp.resolve(beard, 2, resolution=[41, 41])


def test_beard_settings_and_numbers_pinned(sol20):
    # beard's settings are what they were before the DP learnt reach-avoid, periodic axes and
    # curved sets, except for the correction of the interpolation bias, which the exact scheme
    # applies on every grid since issue 19 item 5 (``sharpen``: a new cache key)
    st = sol20.settings
    assert st["resolution"] == [601, 401] and st["box"] == [[-3.0, 3.0], [-1.0, 1.0]]
    assert st["sharpen"] is True
    assert not {"problem", "periodic", "target_face", "curved", "sets_version",
                "truncation"} & set(st)
    # the means: before the correction 0.701098 / 0.7011027 (paper100) and 0.871222 /
    # 0.8712224 (eval10), up to 2.6e-4 below the Richardson extrapolation of the default and
    # the half-spacing grid (0.7011305, 0.8712576), which the corrected grid meets within
    # 2.2e-7 (docs/systems/GROUND_TRUTH.md)
    for name, interp, lookahead in (("paper100", 0.7011259, 0.7011305),
                                    ("eval10", 0.8712568, 0.8712576)):
        starts = Beard().eval_set(name).starts  # the node values' interpolant
        assert float(sol20.value(N, starts, lookahead=False).mean()) == \
            pytest.approx(interp, abs=2e-6)
        # value() takes the DP step at the point (issue 19): no interpolation error between
        # nodes
        assert sol20.mean_on(Beard().eval_set(name)) == pytest.approx(lookahead, abs=2e-6)
    assert sol20.grid_mean("paper100") == sol20.mean_on(Beard().eval_set("paper100"))
    es = Beard().eval_set("eval10")
    np.testing.assert_array_equal(sol20.grid_values("eval10"), sol20.on_set(es).T)


def test_v1_closed_form(beard):
    sol = dp.solve(beard, 1)
    s = math.sqrt(beard.dt) * beard.sigma
    dt = beard.dt

    def m2(x, a):
        return x[:, 1] + dt * (x[:, 0] + x[:, 1] + a)

    x1 = torch.from_numpy(sol.axes[0])
    x2 = torch.from_numpy(sol.axes[1])
    nodes = torch.stack(torch.meshgrid(x1, x2, indexing="ij"), -1).reshape(-1, 2)
    inner = nodes[nodes[:, 1].abs() < 1]
    err_nodes = np.abs(sol.value(1, inner).numpy() - _v1_closed_form(beard, inner.numpy(), m2))
    # at nodes the only error is the cubic interpolation of the exactly smoothed S_0 on the
    # z grid (spacing h_z): |e| <= 1.25 * 9/384 h_z^4 max|S''''|, S = Phi((1-z)/s) - Phi(..),
    # max|S''''| <= 2 max|phi'''| / s^4 (1.25: the Lebesgue constant of the x1 interpolation)
    tol_nodes = 1.25 * _lagrange_bound(sol, 1)
    assert tol_nodes < 3e-5
    assert err_nodes.max() <= tol_nodes, (err_nodes.max(), tol_nodes)
    # between nodes: plus the bilinear interpolation error h^2/8 max|g''| per axis, with
    # |d^2 P/dx2^2| <= (1 + dt)^2 2 max|phi'| / s^2 and |d^2 P/dx1^2| <= dt^2 2 max|phi'| / s^2
    # (the max over actions switches only where |m2| << 1 - 6 s, where every P_a is flat)
    h1 = sol.axes[0][1] - sol.axes[0][0]
    h2 = sol.axes[1][1] - sol.axes[1][0]
    p1 = _phi_derivative_max(1)
    tol = tol_nodes + h2**2 / 8 * (1 + dt) ** 2 * 2 * p1 / s**2 + h1**2 / 8 * dt**2 * 2 * p1 / s**2
    g = torch.Generator().manual_seed(0)
    x = torch.rand(50000, 2, generator=g, dtype=torch.float64) * torch.tensor([3.0, 2.4])
    x = x - torch.tensor([1.5, 1.2])
    x = torch.cat([x, torch.tensor([[0.3, 0.999], [-1.0, -0.9999], [0.0, 1.0], [0.2, -1.0]])])
    err = np.abs(sol.value(1, x).numpy() - _v1_closed_form(beard, x.numpy(), m2))
    assert err.max() <= tol, (err.max(), tol)
    assert tol < 1e-3  # the default resolution resolves the boundary layer


def test_v1_closed_form_rk4(beard):
    # rk4 chain: the mean is the exact flow at constant a (RK4 with 10 substeps: error ~1e-10)
    sol = dp.solve(beard, 1, integrator="rk4", resolution=[61, 101])
    pts = np.array([[0.3, 0.95], [-1.2, 0.5], [1.4, -0.97], [0.0, 0.0], [2.0, -0.2]])

    def m2(x, a):
        out = []
        for xx in x:
            r = solve_ivp(lambda t, y: [-y[0] ** 3 - y[1], y[0] + y[1] + a], (0, beard.dt), xx,
                          rtol=1e-12, atol=1e-13)
            out.append(r.y[1, -1])
        return np.array(out)

    # at arbitrary points use the one-step expectation (exact, no interpolation in x)
    q = sol.q_values(1, torch.from_numpy(pts), exact=True).max(-1).values.numpy()
    np.testing.assert_allclose(q, _v1_closed_form(beard, pts, m2), atol=1e-8)


def test_q_values_interpolation_matches_direct(sol20):
    g = torch.Generator().manual_seed(1)
    x = torch.rand(60, 2, generator=g, dtype=torch.float64) * torch.tensor([3.6, 2.4])
    x = x - torch.tensor([1.8, 1.2])
    for n in (1, N):
        qa = sol20.q_values(n, x)
        qe = sol20.q_values(n, x, exact=True)
        assert qa.shape == (60, 5)
        # the z-grid interpolation bound: axis 2 plus axis 1 times the Lebesgue constant 1.25
        bound = _lagrange_bound(sol20, 1) + 1.25 * _lagrange_bound(sol20, 0)
        assert (qa - qe).abs().max() < bound
    # V_n at nodes is max_a q_n
    x1 = torch.from_numpy(sol20.axes[0][::37])
    x2 = torch.from_numpy(sol20.axes[1][1:-1:23])
    nodes = torch.stack(torch.meshgrid(x1, x2, indexing="ij"), -1).reshape(-1, 2)
    v = sol20.value(N, nodes)
    q = sol20.q_values(N, nodes).max(-1).values
    assert (v - q).abs().max() < 1e-12


def test_value_properties(sol20):
    V = sol20.V
    assert V.shape == (N + 1, 601, 401)
    assert sol20.greedy.shape == (N, 601, 401)
    assert V.min() >= 0.0 and V.max() <= 1.0
    # monotone in n; up to the z-grid interpolation error of each step
    bound = _lagrange_bound(sol20, 1) + 1.25 * _lagrange_bound(sol20, 0)
    assert np.all(V[1:] <= V[:-1] + bound)
    assert (V[N] < V[0] - 0.1).any()
    # zero outside C, including on dC itself (C is open)
    x = torch.tensor([[0.0, 1.0], [0.5, -1.0], [0.0, 1.3], [2.0, -1.01], [5.0, 0.0]],
                     dtype=torch.float64)
    v = sol20.value(N, x)
    assert v[:4].abs().max() == 0.0 and v[4] > 0  # x1 = 5: constant extension, in C
    # the value is an interpolant: exact at nodes
    xi = torch.tensor([[sol20.axes[0][100], sol20.axes[1][17]]])
    assert float(sol20.value(N, xi)[0]) == pytest.approx(V[N, 100, 17], rel=1e-12, abs=0)
    with pytest.raises(ValueError, match="n must be"):
        sol20.value(N + 1, xi)
    with pytest.raises(ValueError, match="n must be"):
        sol20.q_values(0, xi)


def test_greedy_policy_mc_agrees_with_value(beard, sol20):
    pts = torch.tensor([[0.0, 0.95], [0.5, 0.95], [-0.5, 0.95], [-0.3, -0.95], [1.0, 0.5],
                        [1.5, 0.5], [0.0, 0.98], [1.2, 0.7]], dtype=torch.float64)
    paths = 10000
    p, _ = mc.safety_probability(beard, sol20.policy(), pts, N, paths,
                                 generator=torch.Generator().manual_seed(5), dtype=torch.float64)
    v = sol20.value(N, pts).numpy()
    se = np.sqrt(v * (1 - v) / paths)
    assert np.all(np.abs(p - v) <= 4 * se), (p, v, se)
    assert np.all(se > 1e-3)  # the test points are not trivially 0 or 1


def test_policies_never_beat_dp(beard, sol20):
    starts = beard.eval_set("eval10").starts
    v = sol20.value(N, starts).numpy()
    paths = 2000
    se = np.sqrt(v * (1 - v) / paths)
    policies = {
        "dp": sol20.policy(),
        "random": mc.random_policy(beard, torch.Generator().manual_seed(2)),
        "u=-1": mc.constant_policy(beard, -1.0),
        "u=0": mc.constant_policy(beard, 0.0),
    }
    for k, (name, pol) in enumerate(policies.items()):
        p, _ = mc.safety_probability(beard, pol, starts, N, paths,
                                     generator=torch.Generator().manual_seed(10 + k))
        assert np.all(p <= v + 4 * se), name
        if name == "dp":
            # the optimum is attained: grid mean within 4 SE of the mean
            assert abs(p.mean() - v.mean()) <= 4 * math.sqrt(np.sum(se**2)) / len(v)
        else:
            assert p.mean() < v.mean() - 0.01, name


def _refinement(system, n_steps, box=None):
    a = dp.solve(system, n_steps, box=box)
    b = dp.solve(system, n_steps, box=a.settings["box"],
                 resolution=[2 * r - 1 for r in a.settings["resolution"]])
    return a, b


def test_refinement_small_n(beard):
    # the default spacing's stated tolerance: grid means converged to 1e-4 (here N = 5)
    a, b = _refinement(beard, 5, box=[[-2.0, 2.0], [-1.0, 1.0]])
    for name in ("paper100", "eval10"):
        assert abs(a.grid_mean(name) - b.grid_mean(name)) < 1e-4, name
    assert np.abs(a.grid_values("eval10") - b.grid_values("eval10")).max() < 1e-3


@pytest.mark.slow
def test_refinement_default(beard, sol20):
    b = dp.solve(beard, N, resolution=[2 * r - 1 for r in sol20.settings["resolution"]])
    for name in ("paper100", "eval10"):
        assert abs(sol20.grid_mean(name) - b.grid_mean(name)) < 1e-4, name


def test_convergence_report_small(beard):
    rep = dp.convergence_report(beard, 3, resolution=[61, 41])
    assert set(rep["sets"]) == {"eval10", "paper100"}
    for v in ("half_spacing", "wide_box", "fine_quadrature"):
        assert set(rep[v]["eval10"]) == {"max_abs_change", "mean_abs_change", "mean",
                                         "mean_change"}
    assert rep["half_spacing"]["resolution"] == [121, 81]
    assert rep["wide_box"]["box"][1] == [-1.0, 1.0] and rep["wide_box"]["box"][0][0] < -3
    assert rep["fine_quadrature"]["max_abs_change"] < 1e-5
    assert rep["wide_box"]["max_abs_change"] < 1e-6
    assert rep["half_spacing"]["max_abs_change"] < 0.05


def test_box_does_not_matter(beard):
    a = dp.solve(beard, 10, resolution=[301, 201])
    b = dp.solve(beard, 10, resolution=[401, 201], box=[[-4.0, 4.0], [-2.0, 2.0]])
    assert b.settings["box"] == [[-4.0, 4.0], [-1.0, 1.0]]  # cut to the faces of C
    for name in ("paper100", "eval10"):
        assert np.abs(a.grid_values(name) - b.grid_values(name)).max() < 1e-9


def test_dimensions_one_and_three():
    s = 1.0
    one = dp.solve(BM(1, [[s]], faces=(0,)), 8, resolution=401)
    # x1 without noise: evaluated by the linear interpolant (no z grid); V is constant in x1
    two = dp.solve(BM(2, [[0.0, 0], [0, s]], faces=(1,)), 8, resolution=[3, 401])
    assert two.settings["z_grid"][0] is None
    x = torch.linspace(-0.99, 0.99, 15, dtype=torch.float64)
    v1 = one.value(8, x[:, None])
    v2 = two.value(8, torch.stack((torch.zeros_like(x), x), -1))
    assert (v1 - v2).abs().max() < 1e-12
    # 3-D, two independent constrained axes: the safety probability factorises
    three = dp.solve(BM(3, np.diag([0.0, s, s]).tolist(), faces=(1, 2)), 8,
                     resolution=[3, 201, 201])
    y = torch.tensor([[0.0, 0.0, 0.0], [0.5, 0.3, -0.7], [0.0, 0.95, 0.9], [0.0, -0.5, 0.99]],
                     dtype=torch.float64)
    prod = one.value(8, y[:, 1:2]) * one.value(8, y[:, 2:3])
    # spacing 0.01: the 1-D refinement error of this chain is ~1e-5 (checked below)
    assert (three.value(8, y) - prod).abs().max() < 1e-4
    fine = dp.solve(BM(1, [[s]], faces=(0,)), 8, resolution=801)
    assert (fine.value(8, x[:, None]) - v1).abs().max() < 1e-4


def test_gauss_hermite_fallback():
    # correlated constant noise: x2 gets std s sqrt(1.25), x1 does not matter
    s = 0.3
    corr = BM(2, [[s, 0.0], [0.5 * s, s]], faces=(1,))
    diag = BM(2, [[s, 0.0], [0.0, s * math.sqrt(1.25)]], faces=(1,))
    a = dp.solve(corr, 10, resolution=[5, 201], box=[[-1, 1], [-1, 1]])
    b = dp.solve(diag, 10, resolution=[3, 801], box=[[-1, 1], [-1, 1]])
    assert a.settings["scheme"] == "gauss-hermite" and b.settings["scheme"] == "exact"
    x = torch.tensor([[0.0, v] for v in np.linspace(-0.99, 0.99, 23)], dtype=torch.float64)
    d = (a.value(10, x) - b.value(10, x)).abs()
    assert d.max() < 2e-2  # documented: less accurate within a noise scale of dC
    assert d[x[:, 1].abs() <= 0.5].max() < 2e-3
    with pytest.raises(ValueError, match="diagonal"):
        dp.solve(corr, 2, scheme="exact")


def test_validation(beard):
    with pytest.raises(ValueError, match="allowed: euler, rk4"):
        dp.solve(beard, 2, integrator="ode45")
    with pytest.raises(ValueError, match="resolution"):
        dp.solve(beard, 2, resolution=[1, 5])
    with pytest.raises(ValueError, match="faces"):
        dp.solve(beard, 2, box=[[-3, 3], [-0.5, 0.5]])
    with pytest.raises(ValueError, match="empty"):
        dp.solve(beard, 2, box=[[3, -3], [-1, 1]])
    with pytest.raises(ValueError, match="n_steps"):
        dp.solve(beard, -1)
    with pytest.raises(ValueError, match="scheme"):
        dp.solve(beard, 2, scheme="spline")


def test_save_load_and_cache(beard, tmp_path, monkeypatch):
    kw = dict(resolution=[61, 41])
    sol = dp.solve_cached(beard, 3, cache_dir=tmp_path, **kw)
    files = sorted(os.listdir(tmp_path))
    assert len(files) == 1 and files[0].endswith(".h5")
    loaded = dp.load_solution(tmp_path / files[0], beard)
    np.testing.assert_array_equal(loaded.V, sol.V)
    np.testing.assert_array_equal(loaded.greedy, sol.greedy)
    assert loaded.settings["resolution"] == [61, 41]
    x = torch.tensor([[0.1, 0.97], [1.0, -0.5]], dtype=torch.float64)
    assert torch.equal(loaded.value(3, x), sol.value(3, x))
    assert torch.allclose(loaded.q_values(3, x), sol.q_values(3, x), atol=0, rtol=0)
    # reused, not recomputed
    monkeypatch.setattr("pirl_cli.truth.dp.storage.solve",
                        lambda *a, **k: pytest.fail("recomputed"))
    again = dp.solve_cached(beard, 3, cache_dir=tmp_path, **kw)
    np.testing.assert_array_equal(again.V, sol.V)
    monkeypatch.undo()
    # other settings -> another file; nothing temporary left behind
    dp.solve_cached(beard, 3, cache_dir=tmp_path, integrator="rk4", **kw)
    dp.solve_cached(Beard(sigma=0.3), 3, cache_dir=tmp_path, **kw)
    files = sorted(os.listdir(tmp_path))
    assert len(files) == 3 and not any(f.endswith(".tmp") for f in files)
    # a solution without a system evaluates values but not q-values
    bare = dp.load_solution(tmp_path / files[0])
    assert bare.value(3, x).shape == (2,)
    with pytest.raises(ValueError, match="system"):
        bare.q_values(3, x)
    with pytest.raises(ValueError, match="computed for system"):
        dp.load_solution(tmp_path / files[0], Beard(sigma=0.5))
