"""Ground truth at flat walls and corners (issue 19, item 5): the DP's exact scheme against closed
forms on a box-shaped safe set, where ``C`` has faces (grid ends with nodes on them) and corners
(two faces at once).

``Box2``: ``dX = u dt + sigma dW`` in the square ``|x_i| < 1`` with the nine controls
``u in {-1, 0, 1}^2``. One step from ``x`` under ``a`` stays in ``C`` with probability
``F(m) = prod_i [Phi((1 - m_i) / s) - Phi((-1 - m_i) / s)]``, ``m = x + a dt``, ``s = sigma
sqrt(dt)``, so ``V_1(x) = max_a F(x + a dt)`` in closed form and ``V_2(x) = max_a E[1[x' in C]
V_1(x')]`` by a fine product Gauss--Legendre rule over ``C`` (both docs/design.md §5: the DP
recursion of the chain). These pin the treatment of the faces, the corners, the cut hat basis
and the lookahead value at states within a few ``s`` of a wall.
"""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
import torch
from scipy.special import ndtr
from test_dp_systems import Point2

from pirl_cli.systems.base import System
from pirl_cli.truth import dp


class Box2(Point2):
    """A planar single integrator in the square ``|x_i| < 1`` (no obstacle; Point2's dynamics,
    the nine controls ``{-1, 0, 1}^2``)."""

    def __init__(self, sigma: float = 0.5, dt: float = 0.1):
        acts = [list(a) for a in itertools.product((-1.0, 0.0, 1.0), repeat=2)]
        box = [[-1.0, 1.0], [-1.0, 1.0]]
        System.__init__(self, "box2", dt, acts, box, box, None)
        self.sigma = sigma

    def signed_distance(self, x):
        return (1.0 - x.abs()).min(-1).values


def _stay(m: np.ndarray, s: float) -> np.ndarray:
    """``F(m)``: the probability that ``m + s xi`` lies in the square (``m [..., 2]``)."""
    return np.prod(ndtr((1.0 - m) / s) - ndtr((-1.0 - m) / s), axis=-1)


def _v1(y: np.ndarray, acts: np.ndarray, dt: float, s: float) -> np.ndarray:
    return np.max(_stay(y[..., None, :] + dt * acts, s), axis=-1)


def _v2(x: np.ndarray, acts: np.ndarray, dt: float, s: float, order: int = 240) -> np.ndarray:
    """``max_a E[1[x' in C] V_1(x')]`` by Gauss--Legendre on ``C`` cut to ``m +- 9 s``."""
    t, w = np.polynomial.legendre.leggauss(order)
    out = np.empty(x.shape[0])
    for k, xk in enumerate(x):
        best = 0.0
        for a in acts:
            m = xk + dt * a
            lo, hi = np.maximum(m - 9 * s, -1.0), np.minimum(m + 9 * s, 1.0)
            pts = [0.5 * (hi[i] - lo[i]) * t + 0.5 * (hi[i] + lo[i]) for i in range(2)]
            wts = [0.5 * (hi[i] - lo[i]) * w * np.exp(-0.5 * ((pts[i] - m[i]) / s) ** 2)
                   / (s * math.sqrt(2 * math.pi)) for i in range(2)]
            Y = np.stack(np.meshgrid(*pts, indexing="ij"), -1)
            best = max(best, float(np.einsum("i,j,ij->", *wts, _v1(Y, acts, dt, s))))
        out[k] = best
    return out


# states within 2.5 s of a wall (s = 0.158), two of them within reach of a corner
# (between the nodes of the default grid, h = 0.01)
STATES = torch.tensor([[0.9337, 0.1037], [-0.1963, -0.8063], [0.6237, 0.9737],
                       [0.9037, -0.8763], [-0.9563, 0.9537], [0.0037, 0.7137]],
                      dtype=torch.float64)


@pytest.fixture(scope="module")
def box():
    return Box2()


def test_one_step_is_the_closed_form_at_walls_and_corners(box):
    """``q_1(x, a) = F(x + a dt)`` for every action, at the default grid (``h = s / 16``) and
    at a coarse one (``h ~ s``): ``V_0 = 1[C]`` is exact on any grid with nodes on the faces,
    so only the cubic evaluation of the smoothed table errs (<= 1.6e-5 at zfactor 8)."""
    s = box.sigma * math.sqrt(box.dt)
    acts = box.actions.double().numpy()
    want = _stay(STATES.numpy()[:, None, :] + box.dt * acts, s)
    for resolution in (None, [13, 13]):
        sol = dp.solve(box, 1, resolution=resolution)
        q = sol.q_values(1, STATES).numpy()
        assert np.abs(q - want).max() < 1.6e-5, (resolution, np.abs(q - want).max())
        assert np.abs(sol.value(1, STATES).numpy() - want.max(-1)).max() < 1.6e-5


def test_two_steps_match_quadrature_near_walls_and_corners(box, monkeypatch):
    """``V_2`` near the walls against the Gauss--Legendre reference.

    The exact scheme corrects the smoothing bias of the interpolant on every grid (issue 19,
    item 5): within 1e-5 (measured 3.2e-6, the level of the smoothed table's cubic
    evaluation). Without it (``SHARPEN_EXACT = False``, the method before: only where ``h >
    s / 4``) the default grid (``h = s / 16``) is *low* by the interpolation bias of ``g_1``,
    concave next to a wall (measured 6.1e-5; 2.3e-4 at ``h = s / 8``: ``O(h^2)``)."""
    from pirl_cli.truth.dp import solver

    s = box.sigma * math.sqrt(box.dt)
    acts = box.actions.double().numpy()
    want = _v2(STATES.numpy(), acts, box.dt, s)
    sol = dp.solve(box, 2)
    assert sol.settings["sharpen"] is True
    err = np.abs(sol.value(2, STATES).numpy() - want)
    assert err.max() < 1e-5, err.max()
    monkeypatch.setattr(solver, "SHARPEN_EXACT", False)
    plain = dp.solve(box, 2)
    assert "sharpen" not in plain.settings
    err = plain.value(2, STATES).numpy() - want
    assert err.min() < -3e-5 and err.max() < 1e-5, err  # the failure this guards against
    coarse = dp.solve(box, 2, resolution=[17, 17])  # h ~ s / 1.3: the reference can tell
    assert np.abs(coarse.value(2, STATES).numpy() - want).max() > 1e-4
