"""Closed-form continuous-time ground truth for two 1-D systems (docs/design.md §9.2).

The DP of docs/design.md §5 is exact for the Euler chain with step ``dt``; the PDE of Theorem 1 is
its ``dt -> 0`` limit. The two functions here are exact for that limit, so they check the PDE side
(the critic) directly and the chain side (DP, Monte Carlo) in the limit ``dt -> 0``, where the
chain's value exceeds them by the discrete-monitoring bias ``~ 0.58 sigma sqrt(dt) |dV/dL|``.

* :func:`interval_safety`: ``Psi*(t, x)`` for ``dX = u dt + sigma dW``, ``|u| <= u_max``, safe
  set ``(-L, L)``: an eigenfunction series of the HJB equation.
* :func:`first_passage_probability`: ``P[max_{s<=t} X_s >= a]`` for drifted Brownian motion,
  the reach probability of ``reach1d`` under its optimal control ``u = +1``.

Only numpy, scipy and math are used, so the module can be imported anywhere (no torch).
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.special import log_ndtr, ndtr

# Bound |A_n| <= TAIL_CONSTANT / n on the amplitude of the tangent modes n >= 1 (see
# `truncation_bound`): 2 z / (z^2 + b^2 - b) <= 2 z / (z^2 - 1/4) <= 2 / (n pi (1 - 1/(4 pi^2))).
TAIL_CONSTANT = 2.0 / (math.pi * (1.0 - 1.0 / (4.0 * math.pi**2)))
# Smallest dimensionless time sigma^2 t / L^2 accepted for 0 < t (about 22 000 modes there).
TAU_HAT_MIN = 1e-8
# Default guaranteed bound on the truncation error of the series (absolute).
DEFAULT_TOL = 1e-12
_CHUNK = 1 << 22  # entries of one (modes x points) block of the series


def _check_system(u_max: float, sigma: float, L: float) -> None:
    if not (math.isfinite(u_max) and u_max >= 0.0):
        raise ValueError(f"u_max={u_max!r} is invalid: need a finite u_max >= 0")
    if not (math.isfinite(sigma) and sigma > 0.0):
        raise ValueError(f"sigma={sigma!r} is invalid: need a finite sigma > 0")
    if not (math.isfinite(L) and L > 0.0):
        raise ValueError(f"L={L!r} is invalid: need a finite L > 0")


def drift_number(u_max: float, sigma: float, L: float) -> float:
    """``b = a L = u_max L / sigma^2``: the one parameter of the dimensionless problem.

    With ``rho = (L - |x|) / L`` and ``tau_hat = sigma^2 t / L^2`` the HJB of
    :func:`interval_safety` becomes ``V_tau = b V_rho + V_rho_rho / 2`` on ``rho in (0, 1)``, so
    ``Psi*`` depends on ``(u_max, sigma, L, t, x)`` only through ``(b, tau_hat, rho)``.
    """
    return u_max * L / sigma**2


def _principal_condition(zeta: float, b: float) -> float:
    """A function with the sign of ``b S(zeta) - C(zeta)``; its root is the principal mode.

    ``S(zeta) = sin(sqrt zeta) / sqrt zeta`` and ``C(zeta) = cos(sqrt zeta)`` continued to
    ``zeta < 0`` as ``sinh(z) / z`` and ``cosh(z)``, ``z = sqrt(-zeta)``: the Neumann condition
    ``phi'(0) = 0`` of the mode ``exp(b y) S(zeta (1 - y)^2) (1 - y)``. For ``zeta < 0`` it is
    divided by ``cosh z > 0`` (``b tanh(z) / z - 1``) so that it cannot overflow. Both branches
    equal ``b - 1 + O(zeta)`` near 0, so the root is found to absolute precision ~1e-16 in
    ``zeta`` even as ``b -> 1``, where it passes from the tangent to the sinh branch.
    """
    if zeta > 0.0:
        z = math.sqrt(zeta)
        return b * math.sin(z) / z - math.cos(z)
    if zeta < 0.0:
        z = math.sqrt(-zeta)
        return b * math.tanh(z) / z - 1.0
    return b - 1.0


def principal_root(b: float) -> float:
    """``zeta_0`` (signed squared dimensionless wavenumber) of the slowest mode, for ``b >= 0``.

    ``zeta_0 = (k L)^2 > 0`` with ``tan(kL) = kL / b``, ``kL in (0, pi/2]``, when ``b < 1``;
    ``zeta_0 = 0`` (the linear mode ``(L - y) exp(a y)``) when ``b = 1``;
    ``zeta_0 = -(kappa L)^2 < 0`` with ``tanh(kappa L) = kappa L / b``, ``kappa L in (0, b)``,
    when ``b > 1``. The eigenvalue is ``sigma^2 (b^2 + zeta_0) / (2 L^2) > 0``. Exactly one
    eigenvalue lies in ``zeta in (-b^2, pi^2/4]``, where the condition changes sign once
    (``-exp(-b)`` at ``zeta = -b^2`` after multiplying back ``cosh``, ``2 b / pi`` at
    ``pi^2/4``), so bisection finds it; ``b = 0`` gives ``pi^2/4`` (Brownian exit).
    """
    if b == 0.0:
        return math.pi**2 / 4.0
    if b == 1.0:
        return 0.0
    lo, hi = -b * b, math.pi**2 / 4.0
    for _ in range(400):
        mid = 0.5 * (lo + hi)
        if mid in (lo, hi):
            break
        if _principal_condition(mid, b) < 0.0:
            lo = mid
        else:
            hi = mid
    return 0.5 * (lo + hi)


def tangent_roots(b: float, n_modes: int) -> NDArray[np.float64]:
    """``z_n = k_n L``, n = 1..n_modes: the roots of ``tan z = z / b`` in ``(n pi, n pi + pi/2]``.

    Written as ``f(w) = b sin w - (n pi + w) cos w = 0`` with ``z = n pi + w``, ``w in (0, pi/2]``:
    ``f(0) = -n pi < 0``, ``f(pi/2) = b >= 0``, and ``f`` is increasing for ``b >= 1`` and convex
    for ``b < 2`` (``f' = (b - 1) cos w + (n pi + w) sin w``), so there is exactly one root per
    branch of the tangent; vectorised bisection in ``w`` to machine precision, which never
    evaluates trigonometric functions of large arguments. ``b = 0`` gives
    ``w = pi/2`` (the cosine modes of Brownian motion). Asymptotically
    ``z_n = (n + 1/2) pi - b / ((n + 1/2) pi) + O(n^-3)``.
    """
    n = np.arange(1, n_modes + 1, dtype=np.float64) * math.pi
    lo = np.zeros_like(n)
    hi = np.full_like(n, math.pi / 2.0)
    for _ in range(64):
        mid = 0.5 * (lo + hi)
        below = b * np.sin(mid) - (n + mid) * np.cos(mid) < 0.0
        lo = np.where(below, mid, lo)
        hi = np.where(below, hi, mid)
    return n + 0.5 * (lo + hi)


def safety_eigenvalues(u_max: float, sigma: float, L: float = 1.0,
                       n_modes: int = 0) -> NDArray[np.float64]:
    """Decay rates ``lambda_0 < lambda_1 < ... < lambda_{n_modes}`` of the modes of ``Psi*``.

    ``lambda_n = u_max^2 / (2 sigma^2) + sigma^2 k_n^2 / 2 = sigma^2 (b^2 + zeta_n) / (2 L^2)``
    with ``zeta_0 =`` :func:`principal_root` and ``zeta_n = z_n^2`` (:func:`tangent_roots`).
    ``lambda_0`` is the large-``t`` decay rate: ``Psi*(t, x) ~ A_0(x) exp(-lambda_0 t)``.
    """
    _check_system(u_max, sigma, L)
    b = drift_number(u_max, sigma, L)
    zeta0 = principal_root(b)
    scale = sigma**2 / (2.0 * L**2)
    if zeta0 > -1.0:
        rate0 = scale * (b * b + zeta0)
    else:  # b^2 - z^2 = (b - z)(b + z) with b - z = 2 b / (exp(2 z) + 1), no cancellation
        z = math.sqrt(-zeta0)
        rate0 = scale * _sinh_gap(b, z) * (b + z)
    z = tangent_roots(b, n_modes)
    return np.concatenate(([rate0], scale * (b * b + z * z)))


def safety_decay_rate(u_max: float, sigma: float, L: float = 1.0) -> float:
    """``lambda_0 = -lim_{t->oo} d/dt log Psi*(t, x)``, the smallest eigenvalue of the HJB."""
    return float(safety_eigenvalues(u_max, sigma, L)[0])


def _sinh_gap(b: float, z: float) -> float:
    """``b - z`` at the root of ``z = b tanh z``, as ``2 b exp(-2z) / (1 + exp(-2z))``."""
    e = math.exp(-2.0 * z)
    return 2.0 * b * e / (1.0 + e)


def _signed_sinc(w: NDArray[np.float64]) -> NDArray[np.float64]:
    """``sin(sqrt w) / sqrt w``, continued analytically to ``w <= 0`` as ``sinh(z) / z``."""
    z = np.sqrt(np.abs(w))
    pos = np.sinc(z / math.pi)
    neg = np.divide(np.sinh(z), z, out=np.ones_like(z), where=z > 0.0)
    return np.where(w >= 0.0, pos, neg)


def _normalised_norm(zeta: float) -> float:
    """``N(zeta) = int_0^1 rho^2 S(zeta rho^2)^2 d rho``, for ``zeta > -1``.

    ``= (1 - sin(2z)/(2z)) / (2 z^2)`` (``zeta = z^2``), analytic in ``zeta``: the power series
    ``sum_j (-1)^j 2^(2j+1) zeta^j / (2j+3)!`` (``1/3 - zeta/15 + ...``) is used for
    ``|zeta| <= 1``, which avoids the 0/0 at the linear mode ``b = 1``.
    """
    if abs(zeta) <= 1.0:
        return sum((-1) ** j * 2.0 ** (2 * j + 1) * zeta**j / math.factorial(2 * j + 3)
                   for j in range(24))
    z = math.sqrt(zeta)
    return (1.0 - math.sin(2.0 * z) / (2.0 * z)) / (2.0 * zeta)


def _principal_term(b: float, zeta0: float, rho: NDArray[np.float64],
                    tau_hat: float) -> NDArray[np.float64]:
    """The slowest mode ``A_0(rho) exp(-(b^2 + zeta_0) tau_hat / 2)``.

    For ``zeta_0 > -1``, in the normalised form ``exp(-b rho) rho S(zeta_0 rho^2) /
    ((b^2 + zeta_0) N(zeta_0))`` (``S``, ``N``: :func:`_signed_sinc`, :func:`_normalised_norm`),
    which is smooth through the linear mode ``b = 1`` (``A_0 = 3 rho exp(-rho)``). For
    ``zeta_0 <= -1`` (``b > 1.313``), in the overflow-free sinh form
    ``z (exp(-(b - z) rho) - exp(-(b + z) rho)) / (b - (b - z)(b + z))``, ``z = sqrt(-zeta_0)``.
    """
    if zeta0 > -1.0:
        gap = b * b + zeta0
        shape = np.exp(-b * rho) * rho * _signed_sinc(zeta0 * rho**2)
        amp = shape / (gap * _normalised_norm(zeta0))
        return amp * math.exp(-0.5 * gap * tau_hat)
    z = math.sqrt(-zeta0)
    d, s = _sinh_gap(b, z), b + z
    amp = z * (np.exp(-d * rho) - np.exp(-s * rho)) / (b - d * s)
    return amp * math.exp(-0.5 * d * s * tau_hat)


def _tangent_terms(b: float, z: NDArray[np.float64], rho: NDArray[np.float64],
                   tau_hat: float) -> NDArray[np.float64]:
    """``sum_n A_n(rho) exp(-(b^2 + z_n^2) tau_hat / 2)`` over the given tangent roots.

    ``A_n(rho) = exp(-b rho) 2 z_n sin(z_n rho) / (b^2 + z_n^2 - b)``; summed in blocks of
    modes so that memory stays below ``_CHUNK`` entries.
    """
    total = np.zeros_like(rho)
    if z.size == 0 or rho.size == 0:
        return total
    weight = 2.0 * z * np.exp(-0.5 * (b * b + z * z) * tau_hat) / (b * b + z * z - b)
    step = max(1, _CHUNK // rho.size)
    for start in range(0, z.size, step):
        zc = z[start:start + step]
        total += weight[start:start + step] @ np.sin(np.outer(zc, rho))
    return total * np.exp(-b * rho)


def truncation_bound(tau_hat: float, b: float, n_modes: int) -> float:
    """Rigorous bound on ``|sum_{n > n_modes} A_n(rho) exp(-lambda_n t)|``, uniform in ``rho``.

    ``|A_n| <= C / n`` (``C = TAIL_CONSTANT``, from ``z_n > n pi`` and ``b^2 - b >= -1/4``) and
    ``lambda_n t >= (b^2 + n^2 pi^2) tau_hat / 2``; with ``alpha = pi^2 tau_hat / 2`` and
    ``n^2 - m^2 >= (2m + 1)(n - m)`` the tail is at most the geometric series
    ``C / m exp(-b^2 tau_hat / 2) exp(-alpha m^2) / (1 - exp(-alpha (2m + 1)))``,
    ``m = n_modes + 1``.
    """
    m = n_modes + 1
    alpha = 0.5 * math.pi**2 * tau_hat
    log_bound = (math.log(TAIL_CONSTANT / m) - 0.5 * b * b * tau_hat - alpha * m * m
                 - math.log(-math.expm1(-alpha * (2 * m + 1))))
    return math.exp(log_bound)


def modes_needed(tau_hat: float, b: float, tol: float = DEFAULT_TOL) -> int:
    """Smallest number of tangent modes whose :func:`truncation_bound` is ``<= tol``.

    About ``sqrt(2 log(1/tol) / tau_hat) / pi``: 8 modes at the defaults' ``t = 0.1``
    (``tau_hat = 0.064``), ~2 400 at ``tau_hat = 1e-6``. The bound decreases in ``n``, so a
    doubling search followed by bisection finds the smallest one.
    """
    if truncation_bound(tau_hat, b, 0) <= tol:
        return 0
    hi = 1
    while truncation_bound(tau_hat, b, hi) > tol:
        hi *= 2
    lo = hi // 2  # bound(lo) > tol >= bound(hi)
    while hi - lo > 1:
        mid = (lo + hi) // 2
        if truncation_bound(tau_hat, b, mid) > tol:
            lo = mid
        else:
            hi = mid
    return hi


def interval_safety(t: ArrayLike, x: ArrayLike, u_max: float, sigma: float, L: float = 1.0,
                    *, tol: float = DEFAULT_TOL) -> NDArray[np.float64]:
    """``Psi*(t, x) = sup_{|u| <= u_max} P[X_s in (-L, L) for all s in [0, t] | X_0 = x]``.

    For ``dX = u dt + sigma dW``, vectorised (``t`` and ``x`` broadcast together). ``0`` for
    ``|x| >= L``, ``1`` for ``t = 0`` inside, else the eigenfunction series below, truncated so
    that the neglected modes contribute at most ``tol`` (absolute, rigorous: see
    :func:`truncation_bound`; default 1e-12). Round-off comes on top: measured <= 1e-15 for
    ``sigma^2 t / L^2 >= 1e-3`` (against a 40-digit evaluation) and <= 1e-13 down to the
    smallest accepted ``sigma^2 t / L^2 = TAU_HAT_MIN = 1e-8`` (~22 000 modes, ~1 s for 1 000
    points); smaller positive ``t`` raises ``ValueError`` (no short-time expansion: the system's
    ``t`` are multiples of ``dt = 0.1``; at ``t = 0.1`` the series needs 8 modes).

    Derivation. ``V = Psi*`` solves the HJB ``V_t = max_{|u|<=u_max} u V_x + sigma^2/2 V_xx =
    u_max |V_x| + sigma^2/2 V_xx`` on ``(-L, L)``, ``V(t, +-L) = 0``, ``V(0, x) = 1``. ``V`` is
    even and decreasing in ``y = |x|`` so the optimum is bang-bang towards the centre,
    ``u = -u_max sign(x)``, and on ``y in (0, L)``: ``V_t = -u_max V_y + sigma^2/2 V_yy``,
    ``V_y(t, 0) = 0``, ``V(t, L) = 0``. Separation ``V = exp(-lambda t) phi(y)``,
    ``phi = exp(a y) psi``, ``a = u_max / sigma^2``, removes the first derivative:
    ``psi'' = (a^2 - 2 lambda / sigma^2) psi``, ``psi(L) = 0``, and ``phi'(0) = 0`` reads
    ``a psi(0) + psi'(0) = 0``. Hence, with ``b = a L``:

    * ``psi = sin(k (L - y))``, ``tan(kL) = kL / b``, ``lambda = u_max^2/(2 sigma^2) +
      sigma^2 k^2 / 2``: one root in each ``(n pi, n pi + pi/2)``, ``n >= 1``, and one in
      ``(0, pi/2)`` iff ``b < 1`` (``pi/2`` exactly and cosines when ``u_max = 0``);
    * ``b > 1``: instead of the latter, ``psi = sinh(kappa (L - y))``, ``tanh(kappa L) =
      kappa L / b``, ``lambda = u_max^2/(2 sigma^2) - sigma^2 kappa^2 / 2 > 0`` (``kappa < a``);
    * ``b = 1``: instead, ``psi = L - y`` with ``lambda = u_max^2 / (2 sigma^2)``.

    The problem is Sturm-Liouville, ``sigma^2/2 (w phi')' = -lambda w phi`` with weight
    ``w = exp(-2 a y)``, so the modes are orthogonal in ``L^2(w)`` and complete. The
    coefficients of ``V(0) = 1`` are closed form: ``int_0^L w phi dy = exp(-aL) k / (a^2 + k^2)``
    (the eigen-condition kills the term at ``y = 0``), ``int_0^L w phi^2 dy = (L (a^2 + k^2) -
    a) / (2 (a^2 + k^2))``, so with ``rho = (L - y) / L``, ``z = kL``, ``tau_hat = sigma^2 t/L^2``

        Psi* = A_0(rho) exp(-(b^2 + zeta_0) tau_hat / 2)
               + sum_{n>=1} exp(-b rho) 2 z_n sin(z_n rho) / (b^2 + z_n^2 - b)
                 * exp(-(b^2 + z_n^2) tau_hat / 2),

    ``zeta_0 = z_0^2`` (tangent), ``-(kappa L)^2`` (sinh) or ``0`` (linear); ``A_0`` as in
    :func:`_principal_term`, the same formula continued through ``k = i kappa``. ``u_max = 0``
    gives the classical ``sum (4/pi) (-1)^n / (2n+1) cos((2n+1) pi x / 2L) exp(-lambda_n t)``.
    """
    _check_system(u_max, sigma, L)
    t_arr, x_arr = np.broadcast_arrays(np.asarray(t, dtype=np.float64),
                                       np.asarray(x, dtype=np.float64))
    if not np.all(np.isfinite(t_arr)) or np.any(t_arr < 0.0):
        raise ValueError("t must be finite and >= 0")
    tau_hat = sigma**2 * t_arr / L**2
    if np.any((tau_hat > 0.0) & (tau_hat < TAU_HAT_MIN)):
        t_min = TAU_HAT_MIN * L**2 / sigma**2
        raise ValueError(f"0 < t < {t_min:.3g} (sigma^2 t / L^2 below {TAU_HAT_MIN:g}) is not "
                         "supported: the series needs too many modes there")
    rho = (L - np.abs(x_arr)) / L
    inside = rho > 0.0
    out = np.where(inside, 1.0, 0.0)
    out[np.isnan(x_arr)] = np.nan
    active = inside & (tau_hat > 0.0)
    if np.any(active):
        b = drift_number(u_max, sigma, L)
        zeta0 = principal_root(b)
        levels, which = np.unique(tau_hat[active], return_inverse=True)
        z_all = tangent_roots(b, modes_needed(float(levels[0]), b, tol))
        rho_active = rho[active]
        values = np.empty_like(rho_active)
        for i, level in enumerate(levels):
            pick = which == i
            z = z_all[:modes_needed(float(level), b, tol)]
            values[pick] = (_principal_term(b, zeta0, rho_active[pick], float(level))
                            + _tangent_terms(b, z, rho_active[pick], float(level)))
        out[active] = np.clip(values, 0.0, 1.0)
    return out[()]


def first_passage_probability(t: ArrayLike, x: ArrayLike, a: ArrayLike, mu: ArrayLike = 1.0,
                              sigma: ArrayLike = 1.0) -> NDArray[np.float64]:
    """``P[exists s <= t: X_s >= a | X_0 = x]`` for ``dX = mu dt + sigma dW`` (vectorised).

    ``1`` for ``x >= a``; for ``x < a``, ``d = a - x`` and ``t > 0``:

        Phi((-d + mu t) / (sigma sqrt t)) + exp(2 mu d / sigma^2) Phi((-d - mu t) / (sigma sqrt t))

    (``0`` at ``t = 0``). Derivation: for ``mu = 0`` the reflection principle gives
    ``P[M_t >= d, W_t <= d - w] = P[W_t >= d + w]`` for the running maximum ``M`` of
    ``sigma W``; Girsanov's density ``exp(mu W_t / sigma^2 - mu^2 t / (2 sigma^2))`` turns the
    reflected paths' weight into ``exp(2 mu d / sigma^2)`` times that of the path ending at
    ``2d - W_t``, and integrating gives the second term. Limits: ``mu = 0``:
    ``2 Phi(-d / (sigma sqrt t))``; ``t -> oo``: ``1`` if ``mu >= 0``, ``exp(2 mu d / sigma^2)``
    if ``mu < 0``. The second term is evaluated as ``exp(2 mu d / sigma^2 + log Phi(.))`` with
    ``scipy.special.log_ndtr``: the exponent equals ``-(d - mu t)^2 / (2 sigma^2 t)`` to leading
    order, so it never overflows however large ``2 mu d / sigma^2`` is.

    This is the reach probability of ``reach1d`` (``dX = u dt + dW``, target ``x >= 2``,
    ``tau = 2``) under its optimal control ``u = +1``: ``first_passage_probability(2, x, 2)``.
    """
    t_arr, x_arr, a_arr, mu_arr, sigma_arr = np.broadcast_arrays(
        *(np.asarray(v, dtype=np.float64) for v in (t, x, a, mu, sigma)))
    if not np.all(np.isfinite(t_arr)) or np.any(t_arr < 0.0):
        raise ValueError("t must be finite and >= 0")
    if np.any(~(sigma_arr > 0.0)):
        raise ValueError("sigma must be > 0")
    d = a_arr - x_arr
    out = np.where(d <= 0.0, 1.0, 0.0)
    out[np.isnan(d)] = np.nan
    live = (d > 0.0) & (t_arr > 0.0)
    if np.any(live):
        dl, tl, ml, sl = d[live], t_arr[live], mu_arr[live], sigma_arr[live]
        spread = sl * np.sqrt(tl)
        direct = ndtr((ml * tl - dl) / spread)
        reflected = np.exp(2.0 * ml * dl / sl**2 + log_ndtr(-(dl + ml * tl) / spread))
        out[live] = np.clip(direct + reflected, 0.0, 1.0)
    return out[()]
