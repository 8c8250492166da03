"""Closed-form continuous-time ground truth (pirl_cli.systems.analytic) against independent
references.

Every reference here is computed without the eigen-series or the first-passage formula: finite
differences of the HJB (with the max over the control taken at every step, not assumed
bang-bang) and of the backward Kolmogorov equation, the classical Brownian-motion exit series
(cosines and images), a finite-difference eigenvalue, Monte Carlo, and an exact DP of the Euler
chain whose gap to the continuous value must shrink like ``sqrt(dt)`` (docs/design.md §9.2).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.linalg import solve_banded, solveh_banded
from scipy.optimize import curve_fit
from scipy.special import ndtr

from pirl_cli.systems import analytic as an

# -zeta(1/2) / sqrt(2 pi): discrete monitoring at steps dt acts like moving the barrier out by
# BETA sigma sqrt(dt) (Broadie, Glasserman & Kou 1997).
BETA = 0.5825971579390106
DEFAULTS = {"u_max": 1.0, "sigma": 0.8}  # the system that uses interval_safety: b = 1.5625
SYSTEMS = [  # (u_max, sigma): b = 1.5625 (sinh mode), ~1 (linear), 0.3 (tangent), 3.9, 0
    (1.0, 0.8), (0.64, 0.8), (0.3, 1.0), (2.5, 0.8), (0.0, 0.8)]


# ---------------------------------------------------------------- independent references


def _tridiag_solve(lower, diag, upper, rhs):
    """Solve the tridiagonal system with sub-, main and super-diagonal ``lower, diag, upper``."""
    ab = np.zeros((3, diag.size))
    ab[0, 1:] = upper[:-1]
    ab[1] = diag
    ab[2, :-1] = lower[1:]
    return solve_banded((1, 1), ab, rhs)


def _hjb_finite_differences(u_max, sigma, L, times, m=2000, dt=1e-3):
    """``V(t, x)`` on the interior nodes of ``(-L, L)`` from ``V_t = max_u u V_x + s^2/2 V_xx``.

    Central differences (monotone: ``h u_max / sigma^2 < 1``), Crank-Nicolson in time after
    four half-steps of implicit Euler (Rannacher start, which damps the corner of the initial
    data), Dirichlet 0 at ``+-L``. The control is chosen node by node as the maximiser of
    ``u D V``: from ``V^n`` in the explicit half and by policy iteration (Howard) on ``V^{n+1}``
    in the implicit half, so nothing about the bang-bang structure is assumed.
    """
    h = 2.0 * L / m
    x = -L + h * np.arange(1, m)
    diff = sigma**2 / (2.0 * h * h)

    def policy(v):
        padded = np.concatenate(([0.0], v, [0.0]))
        return u_max * np.sign(padded[2:] - padded[:-2])

    def apply(u, v):
        padded = np.concatenate(([0.0], v, [0.0]))
        return (u * (padded[2:] - padded[:-2]) / (2.0 * h)
                + diff * (padded[2:] - 2.0 * v + padded[:-2]))

    def step(v, k, theta):
        rhs = v + (1.0 - theta) * k * apply(policy(v), v) if theta < 1.0 else v
        u = policy(v)
        for _ in range(20):
            lower = -theta * k * (diff - u / (2.0 * h))
            upper = -theta * k * (diff + u / (2.0 * h))
            new = _tridiag_solve(lower, np.full(x.size, 1.0 + 2.0 * theta * k * diff), upper, rhs)
            u_new = policy(new)
            if np.array_equal(u_new, u):
                break
            u = u_new
        return new

    v = np.ones(x.size)
    out, clock = {}, 0
    wanted = {round(t / dt): t for t in times}
    for _ in range(4):
        v = step(v, dt / 2.0, 1.0)
    clock = 2
    while clock < max(wanted):
        v = step(v, dt, 0.5)
        clock += 1
        if clock in wanted:
            out[wanted[clock]] = v.copy()
    return x, out


def _brownian_cosine_series(t, x, sigma, L, terms=400):
    """Classical exit series of ``sigma W`` from ``(-L, L)``: ``sum (4/pi) (-1)^n/(2n+1) ...``."""
    n = np.arange(terms)[:, None]
    k = (2 * n + 1) * math.pi / (2.0 * L)
    return np.sum(4.0 / math.pi * (-1.0) ** n / (2 * n + 1) * np.cos(k * x)
                  * np.exp(-0.5 * sigma**2 * k**2 * t), axis=0)


def _brownian_image_series(t, x, sigma, L, images=60):
    """Method of images: sources ``(-1)^k`` at ``(-1)^k x + 2 k L``, killed density integrated."""
    total = np.zeros_like(x)
    s = sigma * math.sqrt(t)
    for k in range(-images, images + 1):
        xk = (-1) ** k * x + 2 * k * L
        total += (-1) ** k * (ndtr((L - xk) / s) - ndtr((-L - xk) / s))
    return total


def _chain_safety_dp(dt, n_steps, u_max, sigma, L, m=2001):
    """``P[X_0..X_n in (-L, L)]`` of ``X_{k+1} = X_k - dt u_max sign(X_k) + sigma sqrt(dt) xi``.

    Exact up to the grid: ``V_n`` is piecewise constant on ``m`` (odd) cells of ``(-L, L)``, the
    middle one centred at 0, and the Gaussian transition is integrated exactly over each cell
    (normal-CDF differences): a midpoint-type convolution with ``O(h^2)`` error (measured: the
    gaps below change by < 0.1 % from m = 2001 to 4001). ``V_n`` is even, so the chain is
    folded onto the cells ``x >= 0`` (a cell and its mirror image are added), a quarter of the
    work. Returns the centres ``x >= 0`` and ``V_n`` there.
    """
    h = 2.0 * L / m
    centres = h * np.arange((m + 1) // 2)
    edges = np.append(centres - h / 2.0, L)
    mean = centres - dt * u_max * np.sign(centres)
    s = sigma * math.sqrt(dt)
    right = np.diff(ndtr((edges[None, :] - mean[:, None]) / s), axis=1)
    mirrored = np.diff(ndtr((edges[None, :] + mean[:, None]) / s), axis=1)
    mirrored[:, 0] = 0.0  # the middle cell is its own mirror image
    kernel = right + mirrored
    v = np.ones(centres.size)
    for _ in range(n_steps):
        v = kernel @ v
    return centres, v


def _kolmogorov_finite_differences(mu, sigma, a, times, depth=14.0, h=2e-3, dt=1e-3):
    """``P[max_{s<=t} X_s >= a]`` from ``P_t = mu P_x + sigma^2/2 P_xx`` on ``(a - depth, a)``.

    ``P = 1`` at ``a``, ``0`` at ``a - depth`` (far enough that it cannot matter), ``P(0) = 0``;
    central differences, Crank-Nicolson after four implicit half-steps.
    """
    m = round(depth / h)
    x = a - depth + h * np.arange(1, m)
    diff = sigma**2 / (2.0 * h * h)
    lo, up = diff - mu / (2.0 * h), diff + mu / (2.0 * h)

    def step(p, k, theta):
        explicit = np.zeros_like(p)
        if theta < 1.0:
            padded = np.concatenate(([0.0], p, [1.0]))
            explicit = lo * padded[:-2] - 2.0 * diff * p + up * padded[2:]
        rhs = p + (1.0 - theta) * k * explicit
        rhs[-1] += theta * k * up  # the boundary value 1 at a
        return _tridiag_solve(np.full(p.size, -theta * k * lo),
                              np.full(p.size, 1.0 + 2.0 * theta * k * diff),
                              np.full(p.size, -theta * k * up), rhs)

    p = np.zeros(x.size)
    for _ in range(4):
        p = step(p, dt / 2.0, 1.0)
    out, clock = {}, 2
    wanted = {round(t / dt): t for t in times}
    while clock < max(wanted):
        p = step(p, dt, 0.5)
        clock += 1
        if clock in wanted:
            out[wanted[clock]] = p.copy()
    return x, out


def _safety_monte_carlo(x0, t, dt, u_max, sigma, L, seed):
    """Euler paths from the starts ``x0`` under ``u = -u_max sign(x)``: per path, (discretely
    monitored survival, bridge-corrected survival weight).

    The first is the indicator of ``X_0..X_N in (-L, L)`` (biased upwards by monitoring only at
    the steps); the second multiplies it by the Brownian-bridge probability of not crossing
    either barrier between steps, ``1 - exp(-2 d_k d_{k+1} / (sigma^2 dt))`` with ``d`` the
    distances to it, which is exact for the piecewise-constant-drift path.
    """
    rng = np.random.default_rng(seed)
    x = np.array(x0, dtype=float)
    alive = np.abs(x) < L
    weight = alive.astype(float)
    scale = -2.0 / (sigma**2 * dt)
    for _ in range(round(t / dt)):
        new = x - dt * u_max * np.sign(x) + sigma * math.sqrt(dt) * rng.standard_normal(x.size)
        alive &= np.abs(new) < L
        crossing = (np.exp(scale * np.maximum(L - x, 0.0) * np.maximum(L - new, 0.0))
                    + np.exp(scale * np.maximum(L + x, 0.0) * np.maximum(L + new, 0.0)))
        weight *= np.where(alive, 1.0 - crossing, 0.0)  # P[both] is negligible (~exp(-8/dt))
        x = new
    return alive.astype(float), weight


# ---------------------------------------------------------------- interval_safety


@pytest.mark.parametrize(("u_max", "sigma"), SYSTEMS[:4])
def test_interval_matches_hjb_finite_differences(u_max, sigma):
    """The series equals an HJB solve that maximises over u at every node and step.

    The solver is second order (h = dt = 2e-3 and 1e-3: errors <= 8e-6 and 2e-6, ratio 4.00);
    its Richardson extrapolation agrees with the series to ~1e-11 (measured 5e-12 to 6e-11).
    """
    x, coarse = _hjb_finite_differences(u_max, sigma, 1.0, (0.5, 1.0, 2.0), m=1000, dt=2e-3)
    _, fine = _hjb_finite_differences(u_max, sigma, 1.0, (0.5, 1.0, 2.0), m=2000, dt=1e-3)
    for t in coarse:
        exact = an.interval_safety(t, x, u_max, sigma)
        err_coarse = np.max(np.abs(coarse[t] - exact))
        err_fine = np.max(np.abs(fine[t][1::2] - exact))
        assert err_fine < 3e-6, (t, err_fine)
        assert 3.8 < err_coarse / err_fine < 4.2, (t, err_coarse, err_fine)
        extrapolated = (4.0 * fine[t][1::2] - coarse[t]) / 3.0
        assert np.max(np.abs(extrapolated - exact)) < 3e-10, t


def test_interval_brownian_limit():
    """``u_max = 0``: the classical cosine series and the image series of Brownian exit."""
    x = np.linspace(-0.999, 0.999, 401)
    for sigma, L in ((0.8, 1.0), (1.3, 0.5)):
        for t in (1e-3, 0.01, 0.1, 0.5, 1.0, 2.0, 5.0):
            got = an.interval_safety(t, x * L, 0.0, sigma, L)
            images = _brownian_image_series(t, x * L, sigma, L)
            assert np.max(np.abs(got - images)) < 1e-12, (sigma, L, t)
            if sigma**2 * t / L**2 > 0.05:  # where 400 cosines converge
                cosines = _brownian_cosine_series(t, x * L, sigma, L)
                assert np.max(np.abs(got - cosines)) < 1e-12, (sigma, L, t)
    assert an.safety_decay_rate(0.0, 0.8, 1.0) == pytest.approx(math.pi**2 * 0.64 / 8, rel=1e-14)


def test_interval_elementary_properties():
    """Range, symmetry in x, boundary and initial values, monotone in t, |x| and u_max."""
    half = np.linspace(0.0, 1.2, 121)
    x = np.concatenate([-half[:0:-1], half])  # exactly symmetric
    t = np.linspace(0.0, 2.0, 21)[:, None]
    for u_max, sigma in SYSTEMS:
        v = an.interval_safety(t, x, u_max, sigma)
        assert v.shape == (21, 241)
        assert np.all((v >= 0.0) & (v <= 1.0))
        np.testing.assert_allclose(v, v[:, ::-1], rtol=0, atol=4e-15)  # round-off only
        assert np.all(v[:, np.abs(x) >= 1.0] == 0.0)
        assert np.all(v[0, np.abs(x) < 1.0] == 1.0)
        assert np.all(np.diff(v[:, np.abs(x) < 1.0], axis=0) < 0.0)  # strictly, inside
        right = v[1:, (x >= 0.0) & (x <= 1.0)]
        assert np.all(np.diff(right, axis=1) <= 1e-15)
    more = [an.interval_safety(1.0, 0.5, u, 0.8) for u in (0.0, 0.25, 0.5, 1.0, 2.0, 4.0)]
    assert np.all(np.diff(more) > 0.0)
    assert an.interval_safety(0.3, 0.2, 1.0, 0.8) == an.interval_safety([[0.3]], [0.2], 1.0, 0.8)


def _fd_principal_rate(u_max, sigma, L, m):
    """Smallest decay rate of the central-difference generator of ``u = -u_max sign(x)``.

    The tridiagonal operator is symmetrised (its off-diagonals have positive products) and its
    smallest eigenvalue found by inverse iteration with a banded Cholesky solve, which keeps
    relative accuracy where a dense eigensolver would lose it (``eps |A| ~ 1e-9``).
    """
    h = 2.0 * L / m
    x = -L + h * np.arange(1, m)
    u = -u_max * np.sign(x)
    diff = sigma**2 / (2.0 * h * h)
    bands = np.zeros((2, x.size))
    bands[0, 1:] = -np.sqrt((diff + u[:-1] / (2.0 * h)) * (diff - u[1:] / (2.0 * h)))
    bands[1] = 2.0 * diff
    v, rate = np.ones(x.size), 0.0
    for _ in range(30):
        y = solveh_banded(bands, v)
        rate = (v @ v) / (v @ y)
        v = y / np.linalg.norm(y)
    return rate


def test_interval_decay_rate_is_smallest_eigenvalue():
    """``lambda_0`` against a finite-difference eigenvalue (second order, Richardson from
    h = 1e-3 and 5e-4: measured relative gap <= 7e-10); ``Psi*`` decays at that rate."""
    for u_max, sigma in SYSTEMS:
        coarse, fine = (_fd_principal_rate(u_max, sigma, 1.0, m) for m in (2000, 4000))
        lam0 = an.safety_decay_rate(u_max, sigma)
        assert lam0 == pytest.approx((4.0 * fine - coarse) / 3.0, rel=5e-9), (u_max, sigma)
        assert 3.9 < (coarse - lam0) / (fine - lam0) < 4.1
        v10, v12 = an.interval_safety([10.0, 12.0], 0.3, u_max, sigma)
        assert math.log(v10 / v12) / 2.0 == pytest.approx(lam0, rel=1e-10)
    rates = an.safety_eigenvalues(1.0, 0.8, 1.0, 50)
    assert np.all(np.diff(rates) > 0.0)


def test_interval_smooth_through_mode_changes():
    """No jump where the slowest mode changes form: ``b = 1`` (tangent -> linear -> sinh) and
    ``b = 1/tanh(1)`` (where the code switches to the overflow-free sinh formula)."""
    x = np.linspace(-0.99, 0.99, 199)
    for b in (1.0, 1.0 / math.tanh(1.0)):
        sigma = 0.8
        values = [an.interval_safety(0.7, x, b * sigma**2 * (1.0 + eps), sigma)
                  for eps in (-1e-9, -1e-13, 0.0, 1e-13, 1e-9)]
        for v in values[1:]:
            assert np.max(np.abs(v - values[0])) < 1e-8
        assert np.max(np.abs(values[1] - values[3])) < 1e-12


def test_interval_short_time_boundary_layer():
    """Tiny t: only the near barrier matters, crossed by Brownian motion drifting away at
    ``u_max``; the one-barrier first-passage law is then exact to double precision."""
    x = np.concatenate([np.linspace(0.0, 0.99, 100), 1.0 - np.geomspace(1e-7, 1e-2, 60)])
    for u_max, sigma in ((1.0, 0.8), (0.0, 0.8), (5.0, 0.5)):
        for tau_hat in (1.0001e-8, 1e-6, 1e-4):
            t = tau_hat / sigma**2
            got = an.interval_safety(t, x, u_max, sigma)
            near = 1.0 - an.first_passage_probability(t, x, 1.0, -u_max, sigma)
            assert np.max(np.abs(got - near)) < 2e-12, (u_max, tau_hat)


def test_interval_strong_drift_quasi_stationary():
    """``b = 20``: near the barrier ``1 - Psi*`` is the one-barrier passage probability (paths
    that return from the centre, probability ``~exp(-2 b)``, do not register)."""
    u_max, sigma = 12.8, 0.8
    x = np.array([0.6, 0.8, 0.9, 0.95, 0.99, 0.999])
    for t in (0.05, 1.0, 2.0):
        got = an.interval_safety(t, np.concatenate([x, -x]), u_max, sigma)
        near = 1.0 - an.first_passage_probability(t, x, 1.0, -u_max, sigma)
        np.testing.assert_allclose(got, np.concatenate([near, near]), rtol=0, atol=1e-12)


def test_interval_truncation_bound_holds():
    """A loose ``tol`` is honoured against a converged series, and costs fewer modes."""
    x = np.linspace(-0.999, 0.999, 999)
    for t in (1e-3, 0.01, 0.1, 1.0):
        exact = an.interval_safety(t, x, 1.0, 0.8, tol=1e-16)
        for tol in (1e-3, 1e-6, 1e-9):
            assert np.max(np.abs(an.interval_safety(t, x, 1.0, 0.8, tol=tol) - exact)) <= tol
    counts = [an.modes_needed(0.64 * t, 1.5625) for t in (1e-4, 1e-3, 0.01, 0.1, 1.0, 2.0)]
    assert counts == sorted(counts, reverse=True)
    assert counts[-1] <= 4 and counts[0] < 300


def test_interval_monte_carlo():
    """Euler Monte Carlo under bang-bang control (seeded), dt = 5e-4, 10 000 paths per start.

    The Brownian-bridge-corrected estimate must agree with ``Psi*`` within 4 standard errors.
    The plain estimate (monitoring at the steps only) is biased up by about
    ``BETA sigma sqrt(dt) dPsi/dL`` = 0.005 / 0.009 / 0.024 at x = 0 / 0.5 / 0.9 (1.5 to 5.5
    standard errors; measured plain - bridged: 0.0065 / 0.010 / 0.021): it must agree within 4
    standard errors with ``Psi*`` for the barrier moved out to ``L + BETA sigma sqrt(dt)``
    instead, and exceed the corrected estimate on the same paths by more than 4 standard errors
    of the paired difference.
    """
    t, dt, n = 1.0, 5e-4, 10_000
    starts = np.array([0.0, 0.5, 0.9])
    plain, bridged = _safety_monte_carlo(np.repeat(starts, n), t, dt, **DEFAULTS, L=1.0,
                                         seed=2024)
    shift = BETA * DEFAULTS["sigma"] * math.sqrt(dt)
    for j, x0 in enumerate(starts):
        p, w = plain[j * n:(j + 1) * n], bridged[j * n:(j + 1) * n]
        exact = an.interval_safety(t, x0, **DEFAULTS)
        assert abs(w.mean() - exact) < 4.0 * w.std() / math.sqrt(n), (x0, w.mean(), exact)
        shifted = an.interval_safety(t, x0, **DEFAULTS, L=1.0 + shift)
        assert abs(p.mean() - shifted) < 4.0 * p.std() / math.sqrt(n), (x0, p.mean(), shifted)
        assert (p - w).mean() > 4.0 * (p - w).std() / math.sqrt(n), x0
        print(f"x0={x0} bridged={w.mean():.4f} plain={p.mean():.4f} exact={exact:.4f} "
              f"shifted={shifted:.4f} se={w.std() / math.sqrt(n):.4f}/{p.std() / math.sqrt(n):.4f}")


def test_chain_dp_converges_to_continuous_like_sqrt_dt():
    """The Euler chain's safety probability (all of ``X_0..X_N`` checked, bang-bang control) minus
    ``Psi*`` shrinks like ``C sqrt(dt)`` with ``C`` the discrete-monitoring constant
    ``BETA sigma dPsi/dL`` (defaults, t = 1, x = 0, 0.5, 0.9, dt = 0.1 ... 0.003125).

    The next term, ``D dt`` with ``D ~ -0.4``, is not small at these ``dt``: a plain log-log
    slope gives 0.29 / 0.40 / 0.47, but the fit ``C dt^p + D dt`` gives ``p`` = 0.488 / 0.495 /
    0.4995, and with ``p = 1/2`` ``C`` = 0.225 / 0.387 / 1.065 against ``BETA sigma dPsi/dL`` =
    0.232 / 0.392 / 1.098; the slope of the last halving is 0.42 / 0.46 / 0.47.
    """
    u_max, sigma, t = DEFAULTS["u_max"], DEFAULTS["sigma"], 1.0
    steps = np.array([0.1, 0.05, 0.025, 0.0125, 0.00625, 0.003125])
    gaps = []
    for dt in steps:
        centres, v = _chain_safety_dp(dt, round(t / dt), u_max, sigma, 1.0)
        pick = [np.argmin(np.abs(centres - x)) for x in (0.0, 0.5, 0.9)]
        gaps.append(v[pick] - an.interval_safety(t, centres[pick], u_max, sigma))
    gaps = np.array(gaps)
    assert np.all(gaps > 0.0)
    for j, i in enumerate(pick):
        (c, p, _), _ = curve_fit(lambda d, c, p, e: c * d**p + e * d, steps, gaps[:, j],
                                 p0=(0.3, 0.5, 0.0))
        assert abs(p - 0.5) < 0.03, (centres[i], p)
        design = np.stack([np.sqrt(steps), steps], axis=1)
        (c_half, _), *_ = np.linalg.lstsq(design, gaps[:, j], rcond=None)
        dpsi_dl = (an.interval_safety(t, centres[i], u_max, sigma, 1.0 + 1e-5)
                   - an.interval_safety(t, centres[i], u_max, sigma, 1.0 - 1e-5)) / 2e-5
        assert c_half == pytest.approx(BETA * sigma * dpsi_dl, rel=0.05), (centres[i], c_half)
        local = np.diff(np.log(gaps[:, j])) / np.diff(np.log(steps))
        assert 0.4 < local[-1] < 0.55 and local[-1] > local[0], local
        print(f"x={centres[i]:.4f} p={p:.4f} C={c_half:.4f} "
              f"BGK={BETA * sigma * dpsi_dl:.4f} local={np.round(local, 3)}")


def test_interval_rejects_bad_input():
    for kwargs in ({"u_max": -1.0, "sigma": 0.8}, {"u_max": 1.0, "sigma": 0.0},
                   {"u_max": 1.0, "sigma": 0.8, "L": 0.0}):
        with pytest.raises(ValueError):
            an.interval_safety(1.0, 0.0, **kwargs)
    with pytest.raises(ValueError):
        an.interval_safety(-0.1, 0.0, 1.0, 0.8)
    with pytest.raises(ValueError):
        an.interval_safety(1e-9, 0.0, 1.0, 0.8)  # below TAU_HAT_MIN


# ---------------------------------------------------------------- first_passage_probability


@pytest.mark.parametrize(("mu", "sigma", "a"), [(1.0, 1.0, 2.0), (-1.0, 1.0, 2.0),
                                                 (0.5, 0.7, 0.3)])
def test_first_passage_matches_kolmogorov_finite_differences(mu, sigma, a):
    x, fd = _kolmogorov_finite_differences(mu, sigma, a, (0.5, 1.0, 2.0))
    near = x > a - 5.0
    for t, values in fd.items():
        got = an.first_passage_probability(t, x[near], a, mu, sigma)
        assert np.max(np.abs(got - values[near])) < 2e-6, t


def test_first_passage_monte_carlo_reach1d():
    """reach1d under u = +1 from x = 0 and 1.5: exact-in-law random walk at steps dt = 2.5e-3,
    20 000 paths per start (seeded).

    The walk is drifted Brownian motion sampled exactly, so the Brownian-bridge estimate is
    unbiased at any dt (agreement within 4 standard errors); the plain estimate misses crossings
    between steps and must match the formula with the target moved out by ``BETA sqrt(dt)``
    instead, and fall short of the bridged one on the same paths.
    """
    t, dt, n = 2.0, 2.5e-3, 20_000
    starts = np.array([0.0, 1.5])
    rng = np.random.default_rng(7)
    x = np.repeat(starts, n)
    hit = np.zeros(x.size, dtype=bool)
    missed = np.ones(x.size)
    for _ in range(round(t / dt)):
        new = x + dt + math.sqrt(dt) * rng.standard_normal(x.size)
        bridge = np.exp(-2.0 * np.maximum(2.0 - x, 0.0) * np.maximum(2.0 - new, 0.0) / dt)
        hit |= new >= 2.0
        missed *= np.where(hit, 0.0, 1.0 - bridge)
        x = new
    for j, x0 in enumerate(starts):
        reached, plain = 1.0 - missed[j * n:(j + 1) * n], hit[j * n:(j + 1) * n].astype(float)
        exact = an.first_passage_probability(t, x0, 2.0)
        assert abs(reached.mean() - exact) < 4.0 * reached.std() / math.sqrt(n), x0
        shifted = an.first_passage_probability(t, x0, 2.0 + BETA * math.sqrt(dt))
        assert abs(plain.mean() - shifted) < 4.0 * plain.std() / math.sqrt(n), x0
        assert (reached - plain).mean() > 4.0 * (reached - plain).std() / math.sqrt(n)
        print(f"x0={x0} bridged={reached.mean():.4f} plain={plain.mean():.4f} "
              f"exact={exact:.4f} shifted={shifted:.4f} se={reached.std() / math.sqrt(n):.4f}")


def test_first_passage_driftless_is_reflection_principle():
    x = np.linspace(-5.0, 1.999, 300)
    for sigma in (0.3, 1.0, 2.0):
        for t in (1e-4, 0.1, 2.0, 50.0):
            got = an.first_passage_probability(t, x, 2.0, 0.0, sigma)
            np.testing.assert_allclose(got, 2.0 * ndtr((x - 2.0) / (sigma * math.sqrt(t))),
                                       rtol=1e-13, atol=1e-16)


def test_first_passage_limits():
    """``t -> 0``, ``x -> a``, ``t -> oo`` (gambler's ruin ``exp(2 mu d / sigma^2)`` for
    ``mu < 0``, 1 for ``mu > 0``), monotone in ``t`` and ``x``, exactly 1 at or above ``a``."""
    assert an.first_passage_probability(0.0, 1.999, 2.0) == 0.0
    assert an.first_passage_probability(1e-10, 1.9, 2.0) == 0.0
    assert an.first_passage_probability(0.0, 2.0, 2.0) == 1.0
    assert np.all(an.first_passage_probability(1.0, [2.0, 3.0, 1e9], 2.0, -3.0) == 1.0)
    for mu in (-1.0, 0.0, 1.0):
        d = np.geomspace(1e-12, 1e-3, 10)
        near = an.first_passage_probability(1.0, 2.0 - d, 2.0, mu)
        assert np.all(1.0 - near <= 3.0 * d)  # 1 - P ~ 2 phi(0) d / (sigma sqrt t)
        curve = an.first_passage_probability(np.linspace(0.0, 10.0, 101), 0.5, 2.0, mu)
        assert np.all(np.diff(curve) > 0.0)
        assert np.all(np.diff(an.first_passage_probability(1.0, np.linspace(-3, 2, 51), 2.0,
                                                           mu)) > 0.0)
    for mu, sigma, d in ((-1.0, 1.0, 2.0), (-0.3, 0.5, 1.0)):
        far = an.first_passage_probability(1e7, 0.0, d, mu, sigma)
        assert far == pytest.approx(math.exp(2.0 * mu * d / sigma**2), rel=1e-6)
    assert an.first_passage_probability(1e6, 0.0, 2.0, 0.2) == pytest.approx(1.0, abs=1e-12)


def test_first_passage_no_overflow_far_from_target():
    """``exp(2 mu d / sigma^2)`` alone overflows here; the result must not, and must equal a
    40-digit evaluation (mpmath) to 1e-9 relative."""
    mpmath = pytest.importorskip("mpmath")
    mpmath.mp.dps = 40
    cases = [(200.0, -800.0, 5.0, 0.1), (200.0, 0.0, 5.0, 0.1), (1e3, -4e3, 10.0, 0.5),
             (1.0, 1.5, -400.0, 0.5), (2.0, -1e3, 1.0, 1.0)]
    with np.errstate(over="raise", invalid="raise", divide="raise"):
        for t, x, mu, sigma in cases:
            got = an.first_passage_probability(t, x, 2.0, mu, sigma)
            d, s = mpmath.mpf(2.0) - x, sigma * mpmath.sqrt(t)
            ref = (mpmath.ncdf((mu * t - d) / s)
                   + mpmath.exp(2 * mu * d / sigma**2) * mpmath.ncdf((-d - mu * t) / s))
            assert 0.0 <= got <= 1.0
            assert got == pytest.approx(float(ref), rel=1e-9, abs=1e-300), (t, x, mu, sigma)
