"""Ground truth near the boundaries (issue 19, item 5): the near-boundary states, the sub-cell
refinement of curved sets, the one-step lookahead of ``DPSolution.value`` and the check that the
DP is not below the Monte Carlo of its own greedy policy there.

Small 2-D systems only (Point2: a box minus an off-centre disc, optionally a goal disc); the
full dubins check is ``pirl solve system=dubins convergence=true`` (docs/systems/GROUND_TRUTH.md).
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
from test_dp_systems import Point2, Ring

from pirl_cli.jobs.solve import boundary_check
from pirl_cli.truth import dp
from pirl_cli.truth.dp import tables

N = 10


@pytest.fixture(scope="module")
def point():
    return Point2()


@pytest.fixture(scope="module")
def reference(point):
    """A grid fine enough (h = s / 5) to serve as the truth for the coarse ones."""
    return dp.solve(point, N, resolution=[151, 151])


class interpolant_only:  # noqa: N801 (used as a function)
    """A DP solution whose :meth:`value` is the interpolant of its node values (no lookahead)."""

    def __init__(self, sol):
        self._sol = sol

    def __getattr__(self, k):
        return getattr(self._sol, k)

    def value(self, n, x):
        return self._sol.value(n, x, lookahead=False)


def _plain(monkeypatch):
    """The method before: no sub-cell refinement (and, at the call, no lookahead)."""
    monkeypatch.setattr(tables, "SUBCELL_RATIO", 1e9)


def test_boundary_sets_name_every_boundary():
    p = Point2(reach=True)
    sets = dp.boundary_sets(p, count=40)
    assert set(sets) == {"near_dC_faces", "near_dC_curved", "near_dT"}
    r = dp.step_reach(p)
    s = p.sigma * np.sqrt(p.dt)
    assert r == pytest.approx([3 * s + p.dt] * 2)  # 3 std of one step plus the largest drift
    for name, es in sets.items():
        x = es.starts
        assert es.kind == "sample" and x.shape == (40, 2)
        assert bool(p.is_safe(x).all()) and not bool(p.in_target(x).any())
        walls = torch.minimum(1.5 - x[:, 0].abs(), 1.5 - x[:, 1].abs())
        disc = torch.hypot(x[:, 0] - 0.1, x[:, 1] + 0.05) - 0.55
        goal = torch.hypot(x[:, 0] - 0.9, x[:, 1] - 0.8) - 0.4
        near = {"near_dC_faces": walls, "near_dC_curved": disc, "near_dT": goal}[name]
        assert float(near.max()) < r[0] + 1e-12  # within one step's reach of that boundary
    again = dp.boundary_sets(p, count=40)
    assert all(torch.equal(again[k].starts, v.starts) for k, v in sets.items())  # seeded
    assert set(dp.boundary_sets(Ring(0.0))) == {"near_dC_faces"}  # a box C: faces only


def test_subcell_refinement_settings_and_nesting(point, monkeypatch):
    sol = dp.solve(point, 2, resolution=[31, 31])  # h = 0.1, s = 0.095: r = ceil(0.1 / (s/4))
    assert sol.settings["curved"]["refine"] == [5, 5]
    fine, prol = sol._smoothing()
    assert [ax.n for ax in fine] == [151, 151]
    # the fine grid nests the coarse one, and the prolonged table is the same interpolant
    g = torch.from_numpy(sol.V[2])
    gf = tables.prolong(g, prol)
    assert torch.equal(gf[::5, ::5], g)
    x = (torch.rand(500, 2, generator=torch.Generator().manual_seed(3), dtype=torch.float64)
         * 2.9 - 1.45)
    from pirl_cli.truth.dp.grid import gather_eval, linear_part

    coarse = gather_eval(g, [linear_part(ax, x[:, i]) for i, ax in enumerate(sol._axes())])
    finer = gather_eval(gf, [linear_part(ax, x[:, i]) for i, ax in enumerate(fine)])
    assert torch.allclose(coarse, finer, atol=1e-13, rtol=0)
    # a fine enough grid needs none; a change of method changes the cache key
    assert "refine" not in dp.resolve(point, 2, resolution=[151, 151])["curved"]
    key = dp.settings_key(dp.resolve(point, 2, resolution=[31, 31]))
    _plain(monkeypatch)
    st = dp.resolve(point, 2, resolution=[31, 31])
    assert "refine" not in st["curved"] and dp.settings_key(st) != key


def test_lookahead_value(point):
    sol = dp.solve(point, 3, resolution=[31, 31])
    # at nodes: the node values (the DP step there); between: max_a q, 0 outside C
    xs = torch.from_numpy(sol.axes[0][3:28:6])
    nodes = torch.stack(torch.meshgrid(xs, xs, indexing="ij"), -1).reshape(-1, 2)
    inside = point.is_safe(nodes)
    v = sol.value(3, nodes)
    want = torch.from_numpy(sol.V[3][3:28:6, 3:28:6].reshape(-1))
    assert torch.allclose(v[inside], want[inside], atol=1e-12, rtol=0)
    assert float(v[~inside].abs().max()) == 0.0
    x = torch.tensor([[0.83, -0.41], [-1.21, 1.33], [0.1, 0.63]], dtype=torch.float64)
    q = sol.q_values(3, x).max(-1).values
    assert torch.allclose(sol.value(3, x), q, atol=0, rtol=0)
    assert not torch.allclose(sol.value(3, x, lookahead=False), q, atol=1e-4)


def test_subcell_and_lookahead_fix_the_curved_boundary(point, reference, monkeypatch):
    """On a coarse grid (h ~ s), near the obstacle: within 3e-3 of the fine reference (measured
    1.2e-3); the plain fractions with the interpolant were off by ~5e-2."""
    near = dp.boundary_sets(point, count=100)
    x = near["near_dC_curved"].starts
    truth = reference.value(N, x).numpy()
    new = dp.solve(point, N, resolution=[31, 31])
    err_new = np.abs(new.value(N, x).numpy() - truth)
    _plain(monkeypatch)
    old = dp.solve(point, N, resolution=[31, 31])
    assert "refine" not in old.settings["curved"]
    err_old = np.abs(old.value(N, x, lookahead=False).numpy() - truth)
    assert err_new.max() < 3e-3, err_new.max()
    assert err_old.max() > 0.02, err_old.max()  # the failure this guards against
    # near the faces (exact on the grid) the lookahead alone does it
    xf = near["near_dC_faces"].starts
    tf = reference.value(N, xf).numpy()
    assert np.abs(new.value(N, xf).numpy() - tf).max() < 8e-3
    assert np.abs(new.value(N, xf, lookahead=False).numpy() - tf).max() > 0.02


def test_boundary_check_passes_and_can_fail(point, monkeypatch):
    sets = dp.boundary_sets(point, count=8)
    good = dp.solve(point, N, resolution=[31, 31])
    rep = boundary_check(point, good, N, 4000, "euler", 0, sets=sets)
    assert set(rep["sets"]) == {"near_dC_faces", "near_dC_curved"}
    assert rep["passed"], {k: (v["worst_family_margin"], v["mean_margin"])
                           for k, v in rep["sets"].items()}
    assert all(v["below_2se"] <= 2 for v in rep["sets"].values())
    one = rep["sets"]["near_dC_curved"]
    assert len(one["states"]) == len(one["margin"]) == 8 and min(one["se"]) > 0
    # an under-resolved DP (plain fractions, the interpolant, h ~ 1.6 s) is caught
    _plain(monkeypatch)
    bad = dp.solve(point, N, resolution=[21, 21])
    rep = boundary_check(point, interpolant_only(bad), N, 4000, "euler", 0, sets=sets)
    assert not rep["passed"] and rep["worst_margin"] < 0
    assert rep["sets"]["near_dC_curved"]["below_2se"] >= 3
