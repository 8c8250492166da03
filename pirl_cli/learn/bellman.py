"""The model-based Bellman residual of the chain (docs/design.md §9.4; issue 20 item 1).

The data term fits the discrete chain the environment simulates; the PDE term of §1.2 its
continuous-time limit, which differs from the chain by ``O(sqrt(dt))`` near ``dC`` (§9.2). The
chain has its own "physics", its one-step operator, known because the model is. With
``h = n dt`` and ``x in C \\ T``,

    Q(n dt, x, a) = E_xi[ g(n - 1, x'(x, a, xi)) ],   x' = step_euler(x, u_a, xi),  xi ~ N(0, I_w)

with ``g(m, y) = 1[y in T] + 1[y in C \\ T] V(m, y)`` (safety: ``T`` empty), ``V(m, y) =
max_a' Q'(m dt, y, a')`` for ``m >= 1`` and the terminal value once no step is left: ``V(0, y)
= 1`` on ``C \\ T`` for safety (``q([0, y], .) = 1[y in C]``), ``0`` for reach-avoid (``1[y in
T]``). At ``n = 0`` itself the target is that terminal value. This is the recursion of the DP
(docs/design.md §5, §9.1) and of :mod:`pirl_cli.learn.problem`'s rewards, asked at a network's
collocation points. ``x'`` is computed by :meth:`System.step_euler` itself, the environment's
step (one Euler--Maruyama step, periodic coordinates wrapped), so the operator is the chain's.

**Between grid points.** The chain has no value between steps: ``h`` of the residual lies on
the grid ``n dt`` (:func:`bellman_points` draws ``n`` uniformly in ``0..N``, ``N = tau / dt``).
The data term's states lie on the same grid, and every evaluation (DP, Monte Carlo, ``pirl
evaluate``) asks ``h = n dt``; between grid points the network is asked nothing by this term
(its value there is whatever the smooth network interpolates).

**Quadrature**, deterministic rules for ``xi ~ N(0, I_w)`` (:func:`make_rule`):

- ``gauss_hermite``: the tensor Gauss--Hermite rule of ``q`` nodes per axis (``q^w`` nodes),
  exact for polynomials of degree ``2q - 1`` in each coordinate;
- ``cubature3``: the degree-3 spherical--radial rule, ``2 w`` nodes ``+-sqrt(w) e_i`` of weight
  ``1 / (2w)`` (Arasaratnam & Haykin 2009's cubature Kalman filter rule);
- ``cubature5``: the degree-5 rule with ``2 w^2 + 1`` nodes (Stroud 1971, rule E_n^{r^2} 5-2
  in the form of McNamee & Stenger 1967): ``0``; ``+-sqrt(w + 2) e_i``; ``sqrt((w + 2) / 2)
  (+-e_i +- e_j)``, ``i < j``; weights ``2 / (w + 2)``, ``(4 - w) / (2 (w + 2)^2)``,
  ``1 / (w + 2)^2`` (the middle one is negative for ``w > 4``).

**The discontinuity at dC** (``face=True``, what training uses): ``1[x' in C]`` jumps, and any
fixed rule integrates a jump badly within one step's reach of ``dC`` (measured on interval: the
plain 16-point rule is off by up to 0.14 at one step to go). Given ``x``, ``x'`` is exactly
Gaussian, ``N(m, S)`` with ``m = x + dt f(x, a)``, ``S = dt sigma sigma^T`` at ``x``. The set
``I = C \\ T`` (safety: ``C``) is replaced by the half-space of its face nearest to ``m``: with
``d`` its signed distance (``min(d_C, -d_T)``) and ``g = sigma^T grad d(m)``, ``d(x') ~= d(m) +
s zeta``, ``s = sqrt(dt) |g|``, ``zeta = v . xi``, ``v = g / |g|``. So

    E[1_I(x') V(x')] ~= P[zeta > -d(m)/s] * E[V | zeta > -d(m)/s]

with the exact Gaussian mass ``Phi(d(m) / s)`` and the conditional expectation by the Gauss rule
of the *truncated* normal across the face (:func:`truncated_normal_rule`, ``normal_nodes`` =
``algorithm.bellman_nodes`` nodes) times the chosen rule in the ``w - 1`` directions along the
face (rotated by a Householder reflection); the indicator is still applied at every node (a
curved face, a second face). Exact for ``V`` constant on a half-space: the terminal step
(``V(0, .) = 1`` on ``C``) gives ``Phi(d(m)/s)`` itself, the probability of staying inside an
axis-aligned face; for smooth ``V`` the rule converges like a Gauss rule in the number of
nodes. Reach-avoid adds ``P[x' in T] = Phi(d_T(m) / s_T)`` (``V = 1`` there) from the nearest
face of ``T``. First-order in the curvature of ``dC`` (planar's obstacle) and near a corner.
``face=False``: the plain rule on the discontinuous integrand (for the measurements of
tests/test_bellman.py).

Costs: ``B * A * J`` target-network rows per update (``J`` nodes, ``A`` actions, ``B``
points) and one no-grad forward; the residual itself is first-order (no second derivatives):
its rows ride along the boundary rows of the fused workspace (:mod:`pirl_cli.learn.losses`).
"""

from __future__ import annotations

import functools
import itertools
import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch

from pirl_cli.systems.base import System

RULES = ("gauss_hermite", "cubature3", "cubature5")

ValueFn = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]
"""``v_next(m [K, R] long, y [K, R, n]) -> [K, R]``: ``max_a' Q'(m dt, y, a')``."""


@dataclass(frozen=True)
class Rule:
    """A quadrature rule for ``E[F(xi)]``, ``xi ~ N(0, I_w)``: ``sum_j weights[j] F(nodes[j])``."""

    name: str
    nodes: torch.Tensor  # [J, w] (float64)
    weights: torch.Tensor  # [J] (float64), summing to 1

    @property
    def size(self) -> int:
        return int(self.nodes.shape[0])


def gauss_hermite(q: int, w: int) -> Rule:
    """Tensor Gauss--Hermite for the standard normal: ``q^w`` nodes, exact for polynomials of
    degree ``<= 2q - 1`` in each coordinate."""
    z, wt = np.polynomial.hermite_e.hermegauss(int(q))  # weight exp(-z^2 / 2)
    wt = wt / wt.sum()
    nodes = np.array(list(itertools.product(z, repeat=w)), dtype=np.float64).reshape(-1, w)
    weights = np.array([math.prod(c) for c in itertools.product(wt, repeat=w)])
    return Rule("gauss_hermite", torch.from_numpy(nodes), torch.from_numpy(weights))


def cubature3(w: int) -> Rule:
    """The degree-3 spherical--radial rule: ``+-sqrt(w) e_i``, weight ``1 / (2w)`` each."""
    eye = np.eye(w) * math.sqrt(w)
    nodes = np.concatenate((eye, -eye))
    return Rule("cubature3", torch.from_numpy(nodes), torch.full((2 * w,), 1.0 / (2 * w),
                                                                   dtype=torch.float64))


def cubature5(w: int) -> Rule:
    """The degree-5 rule with ``2 w^2 + 1`` nodes (module docstring)."""
    r1, r2 = math.sqrt(w + 2.0), math.sqrt((w + 2.0) / 2.0)
    nodes, weights = [np.zeros(w)], [2.0 / (w + 2.0)]
    for i in range(w):
        for sgn in (1.0, -1.0):
            e = np.zeros(w)
            e[i] = sgn * r1
            nodes.append(e)
            weights.append((4.0 - w) / (2.0 * (w + 2.0) ** 2))
    for i, j in itertools.combinations(range(w), 2):
        for si, sj in itertools.product((1.0, -1.0), repeat=2):
            e = np.zeros(w)
            e[i], e[j] = si * r2, sj * r2
            nodes.append(e)
            weights.append(1.0 / (w + 2.0) ** 2)
    return Rule("cubature5", torch.from_numpy(np.array(nodes)), torch.tensor(weights,
                                                                              dtype=torch.float64))


def make_rule(name: str, nodes: int, w: int) -> Rule:
    """The rule ``algorithm.bellman_rule`` names in ``w`` dimensions (``nodes``: per axis,
    ``gauss_hermite`` only); ``w = 0``: the one node of weight 1."""
    if name not in RULES:
        raise ValueError(f"unknown Bellman rule {name!r}; allowed: {', '.join(RULES)}")
    if w == 0:
        return Rule(name, torch.zeros(1, 0, dtype=torch.float64),
                    torch.ones(1, dtype=torch.float64))
    if name == "gauss_hermite":
        return gauss_hermite(nodes, w)
    if name == "cubature3":
        return cubature3(w)
    return cubature5(w)


def bellman_points(system: System, n_tau: int, u: torch.Tensor
                   ) -> tuple[torch.Tensor, torch.Tensor]:
    """Collocation points of the Bellman term from uniforms ``u [..., 1 + n]``: steps to go
    ``n ~ U{0..N}`` (``N = n_tau``; on the grid ``h = n dt``, module docstring) and ``x ~
    U(Omega_P)``. Returns ``(n [...] long, s = [n dt, x] [..., 1 + n])``."""
    steps = torch.clamp((u[..., 0] * (n_tau + 1)).long(), max=n_tau)
    x = system.omega_P.from_unit(u[..., 1:])
    h = (steps.to(x.dtype) * system.dt).unsqueeze(-1)
    return steps, torch.cat((h, x), dim=-1)


def _normal_std(system: System, dist: Callable, m: torch.Tensor, sig: torch.Tensor
                ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``(d(m), s_n, v)``: a set's signed distance at the step's mean, the step's standard
    deviation along the set's normal there, ``s_n = sqrt(dt) |sigma^T grad d(m)|``, and the
    unit noise direction ``v = sigma^T grad d / |sigma^T grad d|`` (so that ``d(x') ~= d(m) +
    s_n v . xi``); no-grad results."""
    with torch.enable_grad():
        mm = m.detach().requires_grad_(True)
        d = dist(mm)
        grad = None
        if d.requires_grad:  # (a set without a boundary, reach1d's C = R: no graph)
            (grad,) = torch.autograd.grad(d.sum(), mm, allow_unused=True)
    if grad is None:
        grad = torch.zeros_like(m)
    proj = (sig.transpose(-1, -2) @ grad.unsqueeze(-1)).squeeze(-1)  # sigma^T grad d [.., w]
    norm = torch.linalg.vector_norm(proj, dim=-1)
    v = proj / torch.where(norm > 0, norm, torch.ones_like(norm)).unsqueeze(-1)
    # no normal (a kink of d, e.g. equidistant from two walls, or no noise across): any unit
    # direction, the normal there being untruncated (expected_next)
    e1 = torch.zeros_like(v)
    e1[..., 0] = 1.0
    v = torch.where((norm > 0).unsqueeze(-1), v, e1)
    return d.detach(), math.sqrt(system.dt) * norm, v


def _stay(d: torch.Tensor, std: torch.Tensor, closed: bool) -> torch.Tensor:
    """``P[d(x') > 0]`` (``>= 0`` where ``closed``) for ``d(x') ~ N(d, std^2)``; the indicator
    where the step has no noise along the normal."""
    tiny = std <= 1e-12
    p = torch.special.ndtr(d / torch.where(tiny, torch.ones_like(std), std))
    hard = (d >= 0) if closed else (d > 0)
    return torch.where(tiny, hard.to(d.dtype), p)


_DISCRETE = 48  # Gauss--Legendre points discretising a truncated normal (Stieltjes procedure)


def truncated_normal_rule(a: torch.Tensor, q: int) -> tuple[torch.Tensor, torch.Tensor]:
    """The ``q``-point Gauss rule of the standard normal conditioned on ``zeta > a``: nodes and
    weights ``[..., q]`` (weights summing to 1), exact for polynomials of degree ``2q - 1``
    under that conditional law up to the discretisation (``a`` is clamped to ``[-10, 8]``).

    The recurrence coefficients come from the discretised Stieltjes procedure (Gautschi 2004,
    §2.2.3) on a 48-point Gauss--Legendre discretisation of ``[a, max(a, 0) + 10]`` (stable,
    unlike moments), the rule from the eigen-decomposition of the Jacobi matrix (Golub &
    Welsch 1969). At ``a = -10`` it is the Gauss--Hermite rule to ~1e-12.
    """
    dtype = a.dtype
    a = a.clamp(-10.0, 8.0)
    g, gw = np.polynomial.legendre.leggauss(_DISCRETE)
    g, gw = torch.as_tensor(g, dtype=dtype), torch.as_tensor(gw, dtype=dtype)
    hi = a.clamp(min=0.0) + 10.0
    half = (0.5 * (hi - a)).unsqueeze(-1)
    t = a.unsqueeze(-1) + half * (g + 1.0)
    om = half * gw * torch.exp(-0.5 * t * t)
    om = om / om.sum(-1, keepdim=True)
    alpha, beta = [], []
    p_prev, p = torch.zeros_like(t), torch.ones_like(t)
    nrm_prev = torch.ones_like(a)
    for k in range(q):
        nrm = (om * p * p).sum(-1)
        alpha.append((om * t * p * p).sum(-1) / nrm)
        if k:
            beta.append(nrm / nrm_prev)
        bk = beta[-1].unsqueeze(-1) if k else 0.0
        p_prev, p = p, (t - alpha[-1].unsqueeze(-1)) * p - bk * p_prev
        nrm_prev = nrm
    jac = torch.diag_embed(torch.stack(alpha, -1))
    if q > 1:
        off = torch.stack(beta, -1).sqrt()
        jac = jac + torch.diag_embed(off, 1) + torch.diag_embed(off, -1)
    nodes, vecs = torch.linalg.eigh(jac)
    return nodes, vecs[..., 0, :] ** 2


# truncated_normal_rule tabulated over its clamp range [-10, 8] (tabulated_truncated_normal_rule)
TABLE_RANGE = (-10.0, 8.0)
TABLE_POINTS = 2**15 + 1


@functools.lru_cache(maxsize=8)
def _rule_table(q: int) -> tuple[torch.Tensor, torch.Tensor]:
    """:func:`truncated_normal_rule` in float64 at ``TABLE_POINTS`` equidistant lower limits over
    ``TABLE_RANGE``: nodes and weights ``[TABLE_POINTS, q]``."""
    a = torch.linspace(*TABLE_RANGE, TABLE_POINTS, dtype=torch.float64)
    return truncated_normal_rule(a, q)


def tabulated_truncated_normal_rule(a: torch.Tensor, q: int
                                    ) -> tuple[torch.Tensor, torch.Tensor]:
    """:func:`truncated_normal_rule` (the reference, beside it) read from a float64 table in
    the lower limit ``a`` with linear interpolation: what training uses. The rule's nodes and
    weights are smooth in ``a``; at a spacing of 18 / 2^15 the interpolation is within 1.5e-8
    of the float64 rule (measured on 200 000 limits; tests/test_bellman.py pins 1e-7), where the
    rule computed directly in float32 (the training dtype, as before the table) is 1e-5 off,
    and the weights still sum to 1 (a convex combination of two rows that do). Measured on
    planar's ``[8, 16, 25]`` limits per update (K = 8, 16 points x 25 actions): 18.3 ms for the
    direct rule (a 48-point Stieltjes discretisation and a batched 5 x 5 ``eigh``, a third of
    the Bellman term's time), 0.35 ms for the table (built once, 0.5 s)."""
    nodes_t, weights_t = _rule_table(int(q))
    lo, hi = TABLE_RANGE
    t = (a.to(torch.float64).clamp(lo, hi) - lo) * ((TABLE_POINTS - 1) / (hi - lo))
    i = t.floor().long().clamp(max=TABLE_POINTS - 2)
    f = (t - i).unsqueeze(-1)
    nodes = torch.lerp(nodes_t[i], nodes_t[i + 1], f)
    weights = torch.lerp(weights_t[i], weights_t[i + 1], f)
    return nodes.to(a.dtype), weights.to(a.dtype)


def _complement(v: torch.Tensor) -> torch.Tensor:
    """``[..., w, w - 1]``: an orthonormal basis of the complement of the unit vectors ``v
    [..., w]`` (the last columns of the Householder reflection that maps ``e_1`` to ``v``)."""
    w = v.shape[-1]
    e1 = torch.zeros_like(v)
    e1[..., 0] = 1.0
    u = e1 - v
    uu = (u * u).sum(-1, keepdim=True).unsqueeze(-1)
    eye = torch.eye(w, dtype=v.dtype)
    outer = u.unsqueeze(-1) * u.unsqueeze(-2)
    H = eye - 2.0 * outer / torch.where(uu > 1e-24, uu, torch.ones_like(uu))
    H = torch.where(uu > 1e-24, H, eye.expand_as(H))
    return H[..., :, 1:]


def expected_next(
    system: System, steps: torch.Tensor, x: torch.Tensor, rule: Rule, v_next: ValueFn,
    face: bool = True, normal_nodes: int = 5, controls: torch.Tensor | None = None,
) -> torch.Tensor:
    """``E_xi[g(n - 1, step_euler(x, u_a, xi))]`` for every action ``a``: ``[K, B, A]``
    (the system's ``A`` actions, or ``controls [K, B, A, m]``: ``A`` control values per point,
    an actor-critic's controls from its box).

    ``steps [K, B]`` (``n >= 1`` where the result is used), ``x [K, B, n]`` in ``C \\ T``;
    ``v_next`` gives ``max_a' Q'`` (one call, on ``B A J`` rows per member). See the module
    docstring for ``g``, the terminal value and the handling of ``dC`` (``face``): there
    ``rule`` is the rule of the ``w - 1`` directions along the face (:func:`make_rule` with
    ``w - 1``) and ``normal_nodes`` the truncated-normal nodes across it.
    """
    K, B, n = x.shape
    dtype = x.dtype
    if controls is None:
        acts = system.actions.to(dtype)
        ua = acts[None, None].expand(K, B, *acts.shape)
    else:
        ua = controls.to(dtype)
    A, w, mc = ua.shape[2], system.noise_dim, ua.shape[3]
    xa = x[:, :, None, :].expand(K, B, A, n)
    terminal = 0.0 if system.reach else 1.0  # V(0, .) on C \ T
    if rule.nodes.shape[1] != (w - 1 if face else w):
        raise ValueError(f"a rule in {rule.nodes.shape[1]} dimensions, expected "
                         f"{w - 1 if face else w} (face={face}, noise dimension {w})")
    if face:
        m = xa + system.dt * system.drift(xa, ua)
        sig = system.diffusion(xa, ua)  # [K, B, A, n, w]
        if system.reach:
            def d_inside(y):
                return torch.minimum(system.signed_distance(y), -system.target_distance(y))
        else:
            d_inside = system.signed_distance
        d_i, s_i, v = _normal_std(system, d_inside, m, sig)
        p_i = _stay(d_i, s_i, closed=False)
        if system.reach:
            d_t, s_t, _ = _normal_std(system, system.target_distance, m, sig)
            p_t = _stay(d_t, s_t, closed=True)
            p_i = torch.minimum(p_i, 1.0 - p_t)
        tiny = s_i <= 1e-12  # no noise across the face: the untruncated normal
        lower = torch.where(tiny, torch.full_like(d_i, -10.0),
                            -d_i / torch.where(tiny, torch.ones_like(s_i), s_i))
        zeta, omega = tabulated_truncated_normal_rule(lower, normal_nodes)  # [K, B, A, q]
        eta, eta_w = rule.nodes.to(dtype), rule.weights.to(dtype)  # [Jc, w - 1]
        # xi = zeta v + (complement) eta: [K, B, A, q, Jc, w]
        xi = zeta[..., :, None, None] * v[..., None, None, :]
        if w > 1:
            xi = xi + (_complement(v)[..., None, None, :, :] @ eta[:, :, None]).squeeze(-1)
        wts = (omega[..., :, None] * eta_w).flatten(-2)  # [K, B, A, q Jc]
        xi = xi.flatten(-3, -2)
    else:
        xi = rule.nodes.to(dtype).expand(K, B, A, rule.size, w)
        wts = rule.weights.to(dtype)
    J = xi.shape[-2]
    shape = (K, B, A, J)
    y = system.step_euler(xa.unsqueeze(-2).expand(*shape, n),
                          ua.unsqueeze(-2).expand(*shape, mc), xi)  # the env's step
    m_next = (steps - 1).clamp(min=0)
    rows = y.reshape(K, -1, n)
    v_all = v_next(m_next[:, :, None, None].expand(shape).reshape(K, -1), rows).reshape(shape)
    v_all = torch.where((steps == 1)[:, :, None, None], torch.full_like(v_all, terminal), v_all)
    safe = system.is_safe(y)
    tgt = system.in_target(y) & safe
    inside = (safe & ~tgt).to(dtype)
    if not face:
        return ((tgt.to(dtype) + inside * v_all) * wts).sum(-1)
    # E[1_T] + E[1_I V] with I = C \ T: the exact masses, the rule for the smooth part
    return p_t + p_i * (wts * inside * v_all).sum(-1) if system.reach else \
        p_i * (wts * inside * v_all).sum(-1)


def bellman_targets(
    system: System, steps: torch.Tensor, x: torch.Tensor, rule: Rule, v_next: ValueFn,
    face: bool = True, normal_nodes: int = 5, controls: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """The Bellman term's targets ``y [K, B, A]`` at collocation points ``(steps, x)`` and the
    mask ``valid [K, B]`` of the points where the residual is imposed (``x in C \\ T``; outside
    ``C`` the value is 0 and inside ``T`` 1 with nothing to learn, and neither is ever read by
    a target: those rows get no residual). At ``n = 0`` the target is the terminal value
    (safety 1, reach-avoid 0 on ``C \\ T``)."""
    valid = system.is_safe(x) & ~system.in_target(x)
    y = expected_next(system, steps, x, rule, v_next, face, normal_nodes, controls)
    terminal = 0.0 if system.reach else 1.0
    y = torch.where((steps == 0).unsqueeze(-1), torch.full_like(y, terminal), y)
    return y, valid
