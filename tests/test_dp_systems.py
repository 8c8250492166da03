"""The DP beyond beard: 1-D systems against their closed forms as dt -> 0, reach-avoid, periodic
coordinates, safe and target sets that are not boxes (dual-cell fractions), 3-D, refusal of 4-D.

Monte Carlo checks simulate the DP-greedy policy on the very chain the DP solves (Euler), so
``|MC - V| <= 4 SE + the DP's own discretisation error`` (measured here by refinement).
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import torch
from omegaconf import OmegaConf

from pirl_cli.config import ConfigError
from pirl_cli.systems import analytic as an
from pirl_cli.systems.base import System
from pirl_cli.systems.build import build_system
from pirl_cli.truth import dp
from pirl_cli.truth import montecarlo as mc

# -zeta(1/2) / sqrt(2 pi): discrete monitoring at steps dt acts like moving the barrier out by
# BETA sigma sqrt(dt) (Broadie, Glasserman & Kou 1997); as in tests/test_analytic.py
BETA = 0.5825971579390106
STEPS = np.array([0.1, 0.05, 0.025, 0.0125, 0.00625, 0.003125])
CONF = Path(__file__).resolve().parent.parent / "conf" / "system"


def _system(name: str, **overrides):
    cfg = OmegaConf.load(CONF / f"{name}.yaml")
    for k, v in overrides.items():
        cfg[k] = v
    return build_system(cfg)


class Point2(System):
    """``dX = u dt + sigma dW`` in the plane, four unit controls and 0; ``C`` = the box
    ``|x_i| < 1.5`` minus a disc (off-centre, so that no grid line is special); with
    ``reach=True`` the target is a goal disc."""

    state_dim = 2
    noise_dim = 2
    control_dim = 2

    def __init__(self, reach: bool = False, sigma: float = 0.3, dt: float = 0.1):
        acts = [[1.0, 0.0], [0.0, 1.0], [-1.0, 0.0], [0.0, -1.0], [0.0, 0.0]]
        box = [[-1.5, 1.5], [-1.5, 1.5]]
        super().__init__("point2", dt, acts, box, box, None,
                         problem="reach_avoid" if reach else "safety",
                         evaluation={"sets": {"g15": {"grid": [[-1.4, 1.4, 15],
                                                                [-1.4, 1.4, 15]]}}})
        self.sigma = sigma

    def drift(self, x, u):
        return u.to(x) + torch.zeros_like(x)

    @property
    def sigma_diag(self):
        return torch.full((2,), self.sigma, dtype=torch.float64)

    def signed_distance(self, x):
        walls = torch.minimum(1.5 - x[..., 0].abs(), 1.5 - x[..., 1].abs())
        return torch.minimum(walls, torch.hypot(x[..., 0] - 0.1, x[..., 1] + 0.05) - 0.55)

    def target_distance(self, x):
        return 0.4 - torch.hypot(x[..., 0] - 0.9, x[..., 1] - 0.8)

    def describe(self):
        return {**super().describe(), "sigma": self.sigma}


class Ring(System):
    """``(x, psi)``, ``psi`` periodic: ``dx = v cos(psi - phase) dt + s dW``, ``dpsi = w dt +
    s dW`` with turn rates ``w``; ``C = {|x| < 1}``. Shifting ``phase`` shifts ``V`` in psi."""

    state_dim = 2
    noise_dim = 2
    control_dim = 1
    periodic = (1,)

    def __init__(self, phase: float = 0.0):
        box = [[-1.0, 1.0], [-math.pi, math.pi]]
        super().__init__("ring", 0.1, [-2.0, 0.0, 2.0], box, box, None,
                         evaluation={"sets": {"s": {"sample": 50, "seed": 1}}})
        self.phase = float(phase)

    def drift(self, x, u):
        return torch.stack((torch.cos(x[..., 1] - self.phase),
                            u[..., 0].to(x) + torch.zeros_like(x[..., 1])), -1)

    @property
    def sigma_diag(self):
        return torch.tensor([0.2, 0.5], dtype=torch.float64)

    def signed_distance(self, x):
        return 1.0 - x[..., 0].abs()

    def describe(self):
        return {**super().describe(), "phase": self.phase}


class Box4(System):
    """A 4-D box-shaped safety problem (the DP refuses it)."""

    state_dim = 4
    noise_dim = 4
    control_dim = 1

    def __init__(self):
        box = [[-1.0, 1.0]] * 4
        super().__init__("box4", 0.1, [0.0], box, box, None)

    def drift(self, x, u):
        return torch.zeros_like(x)

    @property
    def sigma_diag(self):
        return torch.full((4,), 0.3, dtype=torch.float64)

    def signed_distance(self, x):
        return (1.0 - x.abs()).min(-1).values


def _mc(system, sol, pts, n, paths, seed):
    p, se = mc.safety_probability(system, sol.policy(), pts, n, paths,
                                  generator=torch.Generator().manual_seed(seed),
                                  dtype=torch.float64)
    return p, np.maximum(se, np.sqrt(0.25 / paths) * 0.1)


def _fit_sqrt_dt(steps, gaps):
    """``gaps ~ C sqrt(dt) + D dt`` (least squares): ``C, D``."""
    design = np.stack([np.sqrt(steps), steps], axis=1)
    (c, d), *_ = np.linalg.lstsq(design, gaps, rcond=None)
    return c, d


# ------------------------------------------------------------------------------------------
# 1-D: closed forms in the limit dt -> 0
# ------------------------------------------------------------------------------------------
def test_interval_dp_converges_to_closed_form_like_sqrt_dt():
    """The chain's ``V_N`` minus ``Psi*`` (analytic.interval_safety) shrinks like ``C sqrt(dt)``
    with ``C`` the discrete-monitoring constant ``BETA sigma dPsi/dL`` (t = 1; measured ratio
    C / BGK 0.95 / 0.97 / 0.97 at x = 0 / 0.5 / 0.9, fitted power 0.49-0.50)."""
    from scipy.optimize import curve_fit

    t, xs = 1.0, np.array([0.0, 0.5, 0.9])
    gaps = []
    for step in STEPS:
        system = _system("interval", dt=float(step))
        n = round(t / step)
        sol = dp.solve(system, n)
        assert sol.settings["box"] == [[-1.0, 1.0]] and sol.settings["sharpen"] is True
        v = sol.value(n, torch.from_numpy(xs)[:, None]).numpy()
        gaps.append(v - an.interval_safety(t, xs, 1.0, 0.8))
    gaps = np.array(gaps)
    assert np.all(gaps > 0) and np.all(np.diff(gaps, axis=0) < 0)
    for j, x in enumerate(xs):
        c, _ = _fit_sqrt_dt(STEPS, gaps[:, j])
        dpsi = (an.interval_safety(t, x, 1.0, 0.8, 1 + 1e-5)
                - an.interval_safety(t, x, 1.0, 0.8, 1 - 1e-5)) / 2e-5
        assert c == pytest.approx(BETA * 0.8 * dpsi, rel=0.08), (x, c)
        (_, p, _), _ = curve_fit(lambda d, c, p, e: c * d**p + e * d, STEPS, gaps[:, j],
                                 p0=(0.3, 0.5, 0.0))
        assert abs(p - 0.5) < 0.05, (x, p)


def test_reach1d_dp_converges_to_first_passage_like_sqrt_dt():
    """reach1d's chain reaches less often than continuous time (the target is checked at the
    steps only): ``V_N - Psi* ~ BETA sigma sqrt(dt) dPsi/da < 0`` (measured C / BGK 0.96-1.01)."""
    t, xs = 1.0, np.array([-1.0, 0.0, 1.0, 1.5])
    gaps = []
    for step in STEPS[:5]:
        system = _system("reach1d", dt=float(step))
        n = round(t / step)
        sol = dp.solve(system, n)
        v = sol.value(n, torch.from_numpy(xs)[:, None]).numpy()
        gaps.append(v - an.first_passage_probability(t, xs, 2.0))
    gaps = np.array(gaps)
    assert np.all(gaps < 0) and np.all(np.diff(gaps, axis=0) > 0)
    for j, x in enumerate(xs):
        c, _ = _fit_sqrt_dt(STEPS[:5], gaps[:, j])
        dpsi = (an.first_passage_probability(t, x, 2 + 1e-5)
                - an.first_passage_probability(t, x, 2 - 1e-5)) / 2e-5
        assert c == pytest.approx(BETA * dpsi, rel=0.05), (x, c)


def test_reach1d_target_face_and_truncation():
    system = _system("reach1d")
    sol = dp.solve(system, 20)
    st = sol.settings
    assert st["problem"] == "reach_avoid" and st["target_face"] == [0, "hi", 2.0]
    tr = st["truncation"]
    # the cut: first passage of the fastest drift (u = +1) from 11.1 below the target < 1e-10
    assert tr["drift_bound"] == 1.0 and tr["sigma"] == pytest.approx(1.0)
    assert an.first_passage_probability(2.0, tr["at"], 2.0) <= 1.2e-10
    assert an.first_passage_probability(2.0, tr["at"] + 0.5, 2.0) > 1e-10
    assert st["box"] == [[tr["at"], 2.0]] and sol.axes[0][-1] == 2.0
    x = torch.tensor([[tr["at"] - 5.0], [tr["at"]], [1.999999], [2.0], [2.5], [1e6]],
                     dtype=torch.float64)
    v = sol.value(20, x).numpy()
    assert v[0] == v[1] and 0 < v[1] < 1e-10  # constant extension of a negligible value
    assert 0.9 < v[2] < 1.0 and np.all(v[3:] == 1.0)  # T closed: 1 on and beyond the face
    assert sol.V[20, -1] == pytest.approx(v[2], abs=1e-5)  # the node: the limit from outside T
    # the greedy action is the largest drift towards the target (the closed form's control),
    # wherever the q-values are not all ~0
    for n in range(1, 21):
        live = sol.V[n] > 1e-6
        assert np.all(system.actions[sol.greedy[n - 1][live], 0].numpy() == 1.0), n
    # V_0 = 1[T]
    assert np.all(sol.V[0] == 0) and float(sol.value(0, torch.tensor([[2.0]]))[0]) == 1.0


def test_reach1d_mc_of_greedy_policy():
    system = _system("reach1d")
    sol = dp.solve(system, 20)
    pts = torch.tensor([[-3.0], [-1.0], [0.5], [1.5], [1.95]], dtype=torch.float64)
    v = sol.value(20, pts).numpy()
    p, se = _mc(system, sol, pts, 20, 20000, 3)
    assert np.all(np.abs(p - v) <= 4 * se + 1e-4), (p, v, se)


def test_closed_form_systems_report_closed_form(tmp_path):
    from pirl_cli.jobs.solve import closed_form_check

    system = _system("interval")
    sol = dp.solve(system, 10)
    out = closed_form_check(system, sol, 10, system.eval_set("grid99"))
    assert out["mean_diff"] > 0 and out["max_abs_diff"] < 0.45  # the sqrt(dt) bias, dt = 0.1
    assert len(out["closed_form"]["values"]) == 99


# ------------------------------------------------------------------------------------------
# curved sets: dual-cell fractions
# ------------------------------------------------------------------------------------------
def test_fractions_keep_the_volume_of_curved_sets():
    system = Point2(reach=True)
    sol = dp.solve(system, 1, resolution=[61, 61])
    a, c = sol._fractions()  # on the (sub-cell refined) table the DP smooths
    nf = sol._smoothing()[0][0].n
    assert a.shape == c.shape == (nf, nf) and (nf - 1) % 60 == 0
    h = 3.0 / (nf - 1)
    w = torch.ones(nf, dtype=torch.float64)
    w[0] = w[-1] = 0.5  # trapezoid weights: the dual cells of the face nodes are half cells
    cell = h * h * w[:, None] * w[None, :]
    area_t = math.pi * 0.4**2
    area_c = 9.0 - math.pi * 0.55**2 - area_t
    assert float((cell * a).sum()) == pytest.approx(area_t, rel=2e-3)
    assert float((cell * c).sum()) == pytest.approx(area_c, rel=2e-3)
    assert 0 < float(a.max()) <= 1 and float(a.min()) == 0 and float(c.min()) == 0


@pytest.mark.parametrize("reach", [False, True])
def test_curved_sets_vs_monte_carlo_and_refinement(reach):
    """Box minus an obstacle disc (and a goal disc): the DP hardly moves under refinement (h =
    s/2, s/4, s/8) and the MC of its greedy policy agrees with it."""
    system = Point2(reach=reach)
    s = system.sigma * math.sqrt(system.dt)
    n = 10
    pts = torch.tensor([[-0.6, 0.0], [0.1, 0.7], [0.75, -0.3], [0.4, 0.45], [0.1, -0.75],
                        [0.1, 0.51], [1.45, 0.0]], dtype=torch.float64) + 0.013
    vals = []
    for div in (2, 4, 8):
        r = int(round(3 / (s / div))) + 1
        sol = dp.solve(system, n, resolution=[r, r])
        assert sol.settings["curved"]["method"] == "dual-cell fractions"
        vals.append(sol.value(n, pts).numpy())
    d1, d2 = np.abs(vals[1] - vals[0]), np.abs(vals[2] - vals[1])
    # with the sub-cell refinement of the curved sets and the one-step lookahead of value(),
    # already the coarsest grid is within 1e-3 of the finest (measured: 3.6e-4 / 5.1e-4 at
    # s/2 -> s/4, 2.0e-4 / 4.1e-4 at s/4 -> s/8, safety / reach: at that level the changes no
    # longer halve twice; before, the test allowed 3e-3 at s/4 -> s/8, second order)
    assert d1.max() < 0.001 and d2.max() < 0.0006, (d1, d2)
    p, se = _mc(system, sol, pts, n, 20000, 7)
    assert np.all(np.abs(p - vals[2]) <= 4 * se + d2.max()), (p, vals[2], se)
    assert ((vals[2] > 0.05) & (vals[2] < 0.95)).sum() >= 2  # informative states


def test_disc_safe_set_vs_monte_carlo():
    """Beard with the unit disc as its safe set (bounding box [-1, 1]^2, all of dC curved)."""
    from test_dp import Disc

    system = Disc()
    sol = dp.solve(system, 10, resolution=[161, 161])
    pts = torch.tensor([[0.0, 0.0], [0.5, 0.5], [-0.6, 0.3], [0.2, -0.85]], dtype=torch.float64)
    v = sol.value(10, pts).numpy()
    assert float(sol.value(10, torch.tensor([[0.72, 0.72]]))[0]) == 0.0  # outside the disc
    p, se = _mc(system, sol, pts, 10, 10000, 11)
    assert np.all(np.abs(p - v) <= 4 * se + 0.004), (p, v, se)


# ------------------------------------------------------------------------------------------
# periodic coordinates
# ------------------------------------------------------------------------------------------
def test_periodic_shift_invariance_and_seam():
    a = dp.solve(Ring(0.0), 10, resolution=[81, 64])
    b = dp.solve(Ring(math.pi / 2), 10, resolution=[81, 64])  # across the seam at psi = +-pi
    assert a.settings["periodic"] == [1] and a.settings["box"][1] == [-math.pi, math.pi]
    psi = a.axes[1]
    assert len(psi) == 64 and psi[0] == -math.pi and psi[-1] < math.pi  # no duplicated end
    # V of the shifted system is V shifted by a quarter turn (16 nodes), to the z-grid error
    np.testing.assert_allclose(b.V[10], np.roll(a.V[10], 16, axis=1), atol=2e-5)
    assert np.ptp(a.V[10][60]) > 0.02  # V really depends on psi
    # the interpolant is periodic and continuous across the seam
    x = torch.tensor([[0.3, math.pi - 1e-12], [0.3, -math.pi], [0.3, 3 * math.pi],
                      [0.3, math.pi - 0.5 * (psi[1] - psi[0])]], dtype=torch.float64)
    v = a.value(10, x).numpy()
    assert v[0] == pytest.approx(v[1], abs=1e-9) and v[2] == pytest.approx(v[1], abs=1e-12)
    i = int(np.argmin(np.abs(a.axes[0] - 0.3)))
    vi = a.value(10, x, lookahead=False).numpy()  # the interpolant of the node values
    assert vi[0] == pytest.approx(vi[1], abs=1e-9) and vi[2] == pytest.approx(vi[1], abs=1e-12)
    assert vi[3] == pytest.approx(0.5 * (a.V[10][i, -1] + a.V[10][i, 0]), abs=1e-12)
    # the policy's Monte Carlo (the step wraps psi) agrees with V
    pts = torch.tensor([[0.5, 3.0], [-0.5, -3.0], [0.8, 0.1], [0.0, 1.6]], dtype=torch.float64)
    p, se = _mc(Ring(0.0), a, pts, 10, 10000, 5)
    assert np.all(np.abs(p - a.value(10, pts).numpy()) <= 4 * se + 0.003)


def test_periodic_gauss_hermite_matches_exact():
    # the Gauss-Hermite fallback with a periodic axis (wrapped quadrature points, periodic
    # interpolant) against the exact scheme, away from the faces of C
    a = dp.solve(Ring(0.0), 6, resolution=[61, 32])
    b = dp.solve(Ring(0.0), 6, resolution=[61, 32], scheme="gauss-hermite")
    assert b.settings["scheme"] == "gauss-hermite" and b.settings["periodic"] == [1]
    x = torch.stack(torch.meshgrid(torch.linspace(-0.5, 0.5, 5, dtype=torch.float64),
                                   torch.linspace(-3.1, 3.1, 9, dtype=torch.float64),
                                   indexing="ij"), -1).reshape(-1, 2)
    d = (a.value(6, x) - b.value(6, x)).abs()
    assert d.max() < 1e-2 and d.mean() < 2e-3  # GH integrates the jump at dC roughly


def test_save_load_periodic_and_curved(tmp_path):
    ring = Ring(0.3)
    sol = dp.solve(ring, 3, resolution=[41, 24])
    dp.save_solution(tmp_path / "ring.h5", sol)
    back = dp.load_solution(tmp_path / "ring.h5", ring)
    x = torch.tensor([[0.2, 3.1], [-0.7, -3.14], [0.0, 9.0]], dtype=torch.float64)
    assert torch.equal(back.value(3, x), sol.value(3, x))
    assert torch.equal(back.q_values(3, x), sol.q_values(3, x))
    bare = dp.load_solution(tmp_path / "ring.h5")  # no curved part: values need no system
    assert torch.equal(bare.value(3, x), sol.value(3, x, lookahead=False))  # the interpolant
    point = Point2(reach=True)
    sol = dp.solve(point, 3, resolution=[31, 31])
    dp.save_solution(tmp_path / "point.h5", sol)
    y = torch.tensor([[0.9, 0.8], [0.1, -0.05], [-1.0, 1.0]], dtype=torch.float64)
    back = dp.load_solution(tmp_path / "point.h5", point)
    assert torch.equal(back.value(3, y), sol.value(3, y)) and back.value(3, y)[0] == 1
    assert torch.equal(back.q_values(3, y), sol.q_values(3, y))
    with pytest.raises(ValueError, match="no system"):  # curved sets: the indicators are needed
        dp.load_solution(tmp_path / "point.h5").value(3, y)


def test_dubins_3d_rotation_symmetry_small_grid():
    """dubins (3-D, psi periodic, box minus a centred disc) on a small grid: a quarter turn of
    the arena, ``V(x, y, psi) = V(-y, x, psi + pi/2)``, holds on the nodes."""
    system = _system("dubins")
    sol = dp.solve(system, 3, resolution=[25, 25, 16])
    st = sol.settings
    assert st["periodic"] == [2] and "curved" in st and st["safe_box"][2] == [None, None]
    V = sol.V[3]
    rot = np.transpose(V[::-1, :, :], (1, 0, 2))  # rot[i, j] = V at (x_i, y_j) -> (-y_j, x_i)
    np.testing.assert_allclose(np.roll(rot, -4, axis=2), V, atol=1e-4)
    # inside the obstacle and on the walls V = 0; far from both V is high
    x = torch.tensor([[0.0, 0.0, 0.0], [2.0, 0.5, 1.0], [1.0, 1.0, -2.3]], dtype=torch.float64)
    v = sol.value(3, x).numpy()
    assert v[0] == 0 and v[1] == 0 and v[2] > 0.9


def test_dubins_reach_small_grid():
    system = _system("dubins_reach")
    sol = dp.solve(system, 4, resolution=[33, 33, 16])
    assert sol.settings["problem"] == "reach_avoid" and "target_face" not in sol.settings
    x = torch.tensor([[1.25, 0.0, 0.3], [1.25, 0.2, -3.0], [-1.5, -1.5, 0.0],
                      [0.85, 0.0, 0.0]], dtype=torch.float64)
    v = sol.value(4, x).numpy()
    assert v[0] == 1 and v[1] == 1 and v[2] < 1e-6 and 0.5 < v[3] < 1  # 0.05 short, heading in


# ------------------------------------------------------------------------------------------
# control-dependent noise (interval's control_noise): the exact scheme per noise level
# ------------------------------------------------------------------------------------------
def test_action_noise_exact_scheme_per_level():
    """With sigma depending on the action only, each action's one-step q-value is that of the
    constant-noise system at its own noise level (same grid)."""
    c = 0.5
    s = _system("interval", control_noise=c, actions=[-1.0, 0.0, 1.0])
    sol = dp.solve(s, 1)
    st = sol.settings
    assert st["scheme"] == "exact" and st["action_noise"]["groups"] == [0, 1, 0]
    x = torch.linspace(-0.99, 0.99, 41, dtype=torch.float64)[:, None]
    q = sol.q_values(1, x)
    for k, sig in ((0, 0.8 * np.sqrt(1 + c)), (1, 0.8)):
        ref = _system("interval", sigma=float(sig), actions=[-1.0, 0.0, 1.0])
        rq = dp.solve(ref, 1, resolution=st["resolution"], box=st["box"]).q_values(1, x)
        cols = [0, 2] if k == 0 else [1]
        assert torch.allclose(q[:, cols], rq[:, cols], atol=1e-12, rtol=0)
    assert torch.allclose(q, sol.q_values(1, x, exact=True), atol=2e-5, rtol=0)


# ------------------------------------------------------------------------------------------
# limits
# ------------------------------------------------------------------------------------------
def test_four_dimensions_refused():
    from pirl_cli.jobs.solve import validate_solve

    with pytest.raises(ValueError, match="state dimension 1..3"):
        dp.solve(Box4(), 2)
    cfg = OmegaConf.create({"integrator": "euler", "tau": 1.0})
    with pytest.raises(ConfigError, match="pirl montecarlo") as exc:
        validate_solve(cfg, Box4())
    assert "\n" not in str(exc.value)
