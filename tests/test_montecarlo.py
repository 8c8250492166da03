"""Monte Carlo safety probability: semantics (N + 1 checks), integrators, grids, statistics."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from pirl_cli.systems import Beard
from pirl_cli.systems.base import System
from pirl_cli.systems.evalsets import custom_grid, grid_set, sample_set
from pirl_cli.truth import dp
from pirl_cli.truth import montecarlo as mc


class Drift2D(System):
    """Test system: ``f(x, u) = [0, c + k * u]``, ``sigma = diag(s1, s2)``, ``C = {|x2| < 1}``."""

    state_dim = 2
    noise_dim = 2
    control_dim = 1

    def __init__(self, c=0.0, k=1.0, s1=0.0, s2=0.0, dt=0.1, actions=(0.0,)):
        box = ((-1.0, 1.0), (-1.0, 1.0))
        super().__init__("drift2d", dt, actions, box, box,
                         (((-1.0, 1.0), (1.0, 1.0)), ((-1.0, 1.0), (-1.0, -1.0))))
        self.c, self.k, self.s1, self.s2 = float(c), float(k), float(s1), float(s2)

    def drift(self, x, u):
        return torch.stack((torch.zeros_like(x[..., 0]), self.c + self.k * u[..., 0]), -1)

    def diffusion(self, x, u):
        d = torch.tensor([self.s1, self.s2], dtype=x.dtype)
        return torch.diag_embed(d.expand(*x.shape[:-1], 2))

    def signed_distance(self, x):
        return 1.0 - x[..., 1].abs()

    def describe(self):
        return {**super().describe(), "c": self.c, "k": self.k, "s1": self.s1, "s2": self.s2}


def gen(seed=0):
    return torch.Generator().manual_seed(seed)


def test_n_steps_zero_checks_x0_only():
    sys = Drift2D(c=5.0)  # would leave C at once if a step were taken
    starts = torch.tensor([[0.0, 0.5], [0.0, 1.0], [0.0, -1.0], [0.3, 1.5], [0.0, -0.999]])
    p, se = mc.safety_probability(sys, mc.constant_policy(sys, 0.0), starts, 0, 7,
                                  generator=gen())
    np.testing.assert_array_equal(p, [1.0, 0.0, 0.0, 0.0, 1.0])
    np.testing.assert_array_equal(se, 0.0)


@pytest.mark.parametrize("integrator", ["euler", "rk4"])
def test_last_state_is_checked(integrator):
    # deterministic: x2_k = 0.25 k (exact in binary); X_4 = 1.0 lies on dC, which is unsafe
    sys = Drift2D(c=2.5)
    starts = torch.tensor([[0.0, 0.0]])
    pol = mc.constant_policy(sys, 0.0)
    kw = dict(generator=gen(), integrator=integrator, dtype=torch.float64)
    p3, _ = mc.safety_probability(sys, pol, starts, 3, 5, **kw)  # X_0..X_3 = 0..0.75
    p4, _ = mc.safety_probability(sys, pol, starts, 4, 5, **kw)  # X_4 = 1.0: unsafe at last step
    assert p3[0] == 1.0
    assert p4[0] == 0.0
    # unsafe only after N steps: safe
    p_before, _ = mc.safety_probability(sys, pol, torch.tensor([[0.0, 0.01]]), 3, 5, **kw)
    assert p_before[0] == 1.0


def test_rk4_reevaluates_the_policy_inside_the_step():
    # dx2/dt = u = 2 x2 from x2 = 0.46: Euler gives 0.46 * 1.2^4 = 0.954 (safe); the exact flow
    # 0.46 e^0.8 = 1.024 (unsafe). RK4 with the control held at u(X_k) would match Euler.
    sys = Drift2D()

    def pol(n, x):
        return 2.0 * x[:, 1:2]

    starts = torch.tensor([[0.0, 0.46]])
    kw = dict(generator=gen(), dtype=torch.float64)
    pe, _ = mc.safety_probability(sys, pol, starts, 4, 3, integrator="euler", **kw)
    pr, _ = mc.safety_probability(sys, pol, starts, 4, 3, integrator="rk4", **kw)
    assert pe[0] == 1.0 and pr[0] == 0.0
    p3, _ = mc.safety_probability(sys, pol, starts, 3, 3, integrator="rk4", **kw)
    assert p3[0] == 1.0  # 0.46 e^0.6 = 0.838


def test_rk4_flow_matches_exponential():
    sys = Drift2D()

    def pol(n, x):
        return -x[:, 1:2]

    x0 = torch.tensor([[0.0, 0.8]], dtype=torch.float64)
    n = torch.tensor([1])
    x1 = mc._rk4_flow(sys, pol, n, x0, pol(n, x0), substeps=10)
    # classical RK4 on x' = -x multiplies by R(z) = 1 + z + z^2/2 + z^3/6 + z^4/24, z = -h
    z = -0.01
    r = 1 + z + z**2 / 2 + z**3 / 6 + z**4 / 24
    assert abs(float(x1[0, 1]) - 0.8 * r**10) < 1e-15
    assert abs(float(x1[0, 1]) - 0.8 * math.exp(-0.1)) < 1e-11  # RK4 global error ~7e-12


def test_batches_and_bookkeeping():
    # mixed safe/unsafe deterministic starts, paths spanning several batches
    sys = Drift2D(c=2.5)
    starts = torch.tensor([[0.0, 0.0], [0.0, 0.3], [0.0, -0.6], [0.0, 1.2]])
    calls = []
    p, _ = mc.safety_probability(sys, mc.constant_policy(sys, 0.0), starts, 2, 7,
                                 generator=gen(), batch_size=5,
                                 progress=lambda d, t: calls.append((d, t)))
    # x2 after 2 steps: 0.5, 0.8, -0.1 (safe); start 1.2 unsafe
    np.testing.assert_array_equal(p, [1.0, 1.0, 1.0, 0.0])
    assert calls[-1] == (28, 28) and len(calls) == 6
    p, _ = mc.safety_probability(sys, mc.constant_policy(sys, 0.0), starts, 3, 7,
                                 generator=gen(), batch_size=5)
    np.testing.assert_array_equal(p, [1.0, 0.0, 1.0, 0.0])  # 0.3 + 0.75 = 1.05


@pytest.mark.parametrize("noise", ["float32", "float64"])
def test_brownian_motion_matches_exact_dp(noise):
    # driftless: x2' = x2 + sqrt(dt) s xi; DP of the same chain is exact up to ~1e-5; with the
    # noise drawn in either dtype
    sys = Drift2D(s1=0.5, s2=1.0)
    n_steps, paths = 10, 20000
    sol = dp.solve(sys, n_steps, resolution=[3, 801], box=[[-1, 1], [-1, 1]])
    starts = torch.tensor([[0.0, 0.0], [0.0, 0.5], [0.3, -0.9], [0.0, 0.97]])
    p, se = mc.safety_probability(sys, mc.constant_policy(sys, 0.0), starts, n_steps, paths,
                                  generator=gen(3), noise=noise)
    v = sol.value(n_steps, starts.double()).numpy()
    se_v = np.sqrt(v * (1 - v) / paths)
    assert np.all(v > 0.01) and np.all(v < 0.9)  # non-trivial probabilities
    assert np.all(np.abs(p - v) <= 4 * se_v), (p, v, se_v)
    np.testing.assert_allclose(se, np.sqrt(p * (1 - p) / paths))


@pytest.mark.parametrize("noise", ["float32", "float64"])
def test_noise_is_drawn_in_its_dtype(noise):
    """The chain by hand: per step, ``randn(alive, w)`` in the ``noise`` dtype from the one
    generator, used in float64 by the step, unsafe paths dropped in order; float32 is the
    default and another stream than float64."""
    sys = Drift2D(c=0.3, s1=0.2, s2=0.6)
    starts = torch.tensor([[0.0, 0.0], [0.1, 0.6], [0.0, -0.8]], dtype=torch.float64)
    n_steps, paths = 6, 50
    p, _ = mc.safety_probability(sys, mc.constant_policy(sys, 0.0), starts, n_steps, paths,
                                 generator=gen(9), noise=noise)
    g = gen(9)
    sidx = torch.arange(3 * paths) // paths
    x = starts[sidx]
    u = torch.zeros(1, 1, dtype=torch.float64)
    for _ in range(n_steps):
        xi = torch.randn(x.shape[0], 2, generator=g, dtype=mc.NOISE_DTYPES[noise]).double()
        x = sys.step_euler(x, u.expand(x.shape[0], 1), xi)
        ok = sys.is_safe(x)
        x, sidx = x[ok], sidx[ok]
    want = torch.bincount(sidx, minlength=3).double().numpy() / paths
    np.testing.assert_array_equal(p, want)
    default, _ = mc.safety_probability(sys, mc.constant_policy(sys, 0.0), starts, n_steps,
                                       paths, generator=gen(9))
    assert np.array_equal(default, p) == (noise == mc.NOISE == "float32")
    with pytest.raises(ValueError, match="noise='float16' is unknown"):
        mc.safety_probability(sys, mc.constant_policy(sys, 0.0), starts, 1, 1,
                              generator=gen(), noise="float16")


def test_beard_nominal_statistics_and_seed_repeat():
    sys = Beard()
    pol = mc.nominal_policy(sys)
    starts = torch.tensor([[0.0, 0.0], [0.5, 0.5], [-1.0, 0.9]])
    a = mc.safety_probability(sys, pol, starts, 20, 3000, generator=gen(7))
    b = mc.safety_probability(sys, pol, starts, 20, 3000, generator=gen(7))
    c = mc.safety_probability(sys, pol, starts, 20, 3000, generator=gen(8))
    np.testing.assert_array_equal(a[0], b[0])
    assert not np.array_equal(a[0], c[0])
    # two independent estimates agree within their combined noise
    assert np.all(np.abs(a[0] - c[0]) <= 4 * np.sqrt(a[1] ** 2 + c[1] ** 2) + 1e-12)
    assert np.all((a[0] >= 0) & (a[0] <= 1))


def test_policies():
    sys = Beard()
    x = torch.randn(50, 2)
    n = torch.full((50,), 3)
    u = mc.random_policy(sys, gen())(n, x)
    assert u.shape == (50, 1)
    assert set(u[:, 0].tolist()) <= set(sys.actions[:, 0].tolist())
    assert len(set(u[:, 0].tolist())) > 1
    assert mc.constant_policy(sys, 0.5)(n, x).shape == (50, 1)
    q = torch.zeros(50, sys.num_actions)
    q[:, 3] = 1.0
    np.testing.assert_array_equal(mc.greedy_policy(sys, lambda n, x: q)(n, x)[:, 0], 0.5)
    with pytest.raises(ValueError, match="entries"):
        mc.constant_policy(sys, [0.0, 1.0])
    with pytest.raises(ValueError, match="nominal"):
        mc.nominal_policy(Drift2D())


def test_input_validation():
    sys = Beard()
    pol = mc.constant_policy(sys, 0.0)
    s = torch.zeros(2, 2)
    with pytest.raises(ValueError, match="paths"):
        mc.safety_probability(sys, pol, s, 5, 0, generator=gen())
    with pytest.raises(ValueError, match="n_steps"):
        mc.safety_probability(sys, pol, s, -1, 5, generator=gen())
    with pytest.raises(ValueError, match="allowed: euler, rk4"):
        mc.safety_probability(sys, pol, s, 5, 5, generator=gen(), integrator="heun")
    with pytest.raises(ValueError, match="shape"):
        mc.safety_probability(sys, pol, torch.zeros(2, 3), 5, 5, generator=gen())
    with pytest.raises(ValueError, match="policy returned"):
        mc.safety_probability(sys, lambda n, x: torch.zeros(x.shape[0]), s, 5, 5,
                              generator=gen())


def test_grid_ordering():
    """Starts enumerate the first varying coordinate fastest; reshape gives axis order."""
    es = Beard().eval_set("eval10")
    x1, x2 = es.axes
    np.testing.assert_allclose(x1, np.linspace(-1.2, 1.2, 10))
    np.testing.assert_allclose(x2, np.linspace(-0.9, 0.9, 10))
    assert es.starts.shape == (100, 2)
    np.testing.assert_allclose(es.starts[1].numpy(), [x1[1], x2[0]])  # x1 fastest
    vals = es.starts[:, 0] + 10.0 * es.starts[:, 1]
    grid = es.reshape(vals)
    assert grid.shape == (10, 10)
    for i in (0, 3, 9):
        for j in (0, 5, 9):
            assert grid[i][j] == pytest.approx(x1[i] + 10.0 * x2[j])
    np.testing.assert_array_equal(es.flat(grid), vals.numpy())
    # a non-square custom grid, and a 3-D slice with a fixed coordinate
    c = custom_grid([[0, 1], [-2, 2]], [3, 5], 2)
    assert c.starts.shape == (15, 2) and c.shape == (3, 5)
    np.testing.assert_allclose(c.starts[1].numpy(), [0.5, -2.0])
    np.testing.assert_allclose(c.starts[3].numpy(), [0.0, -1.0])
    assert c.reshape(c.starts[:, 1])[0][4] == 2.0
    sl = grid_set("slice", [[-1, 1, 4], 0.5, [0, 2, 3]], 3)
    assert sl.shape == (4, 3) and sl.dims == [0, 2] and sl.fixed == {1: 0.5}
    assert bool((sl.starts[:, 1] == 0.5).all())
    g = sl.reshape(sl.starts[:, 0] + 100 * sl.starts[:, 2])
    assert g[3][2] == pytest.approx(1 + 200)
    doc = sl.to_json(sl.starts[:, 0])
    assert len(doc["axes"]) == 2 and np.asarray(doc["values"]).shape == (4, 3)
    # a seeded sample: the same states every time
    a, b = sample_set("s", 50, 3, [[0, 1], [0, 2]]), sample_set("s", 50, 3, [[0, 1], [0, 2]])
    assert torch.equal(a.starts, b.starts) and a.starts[:, 1].max() <= 2
    assert "points" in a.to_json(a.starts[:, 0])
    p100 = Beard().eval_set("paper100")
    assert p100.shape == (100, 100) and p100.axes[0][0] == -1.5 and p100.axes[1][-1] == 1.2


def test_grid_validation():
    with pytest.raises(ValueError, match="empty box"):
        custom_grid([[1, 1], [0, 1]], 4, 2)
    with pytest.raises(ValueError, match="empty box"):
        custom_grid([[0, 1], [2, 1]], 4, 2)
    with pytest.raises(ValueError, match="lo <= hi and n >= 1"):
        grid_set("g", [[0, 1, 0], [0, 1, 3]], 2)
    with pytest.raises(ValueError, match="unknown evaluation set"):
        Beard().eval_set("paper")
    with pytest.raises(ValueError, match="values for the"):
        Beard().eval_set("eval10").reshape(np.zeros(7))
    with pytest.raises(ValueError, match="2 coordinates"):
        grid_set("g", [[0, 1, 3]], 2)


def test_plot_safety_map(tmp_path):
    from pirl_cli import plots

    es = custom_grid([[-1.5, 1.5], [-1.2, 1.2]], [12, 9], 2)
    x1, x2 = es.axes
    grid = es.reshape((es.starts[:, 1].abs() < 1).double()).T  # image order for the map
    out = plots.plot_safety_map(tmp_path / "map.png", x1, x2, grid, system=Beard(), title="t")
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["map.png"]  # no temporary left
    with pytest.raises(ValueError, match="shape"):
        plots.plot_safety_map(tmp_path / "bad.png", x1, x2, grid.T)
