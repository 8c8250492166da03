"""Where the physics terms are imposed: the collocation samplers (docs/design.md §3; issue 20
item 3), and the physics weight's schedule in the update count.

``algorithm.collocation`` chooses how the collocation points of the PDE term (``S_P``,
``h ~ [0, tau]``) and of the chain's Bellman term (``h = n dt``, ``n in 0..N``,
:func:`pirl_cli.learn.bellman.bellman_points`) are drawn, per member and per update, from the
member's own row of uniforms (:mod:`pirl_cli.learn.rng`: a fixed number of uniforms per row, so
member ``k`` of an ensemble is its standalone run, bit for bit, in every mode):

- ``uniform`` (the default, the paper's): ``u ~ U[0, 1)^(1 + n)`` per point, mapped onto
  ``[0, tau] x omega_P`` (the Bellman term: ``n = floor(u_0 (N + 1))``). Nothing else is drawn:
  runs are what they were before the option existed.
- ``lhs``: a Latin hypercube of the ``M`` points in the unit cube of ``(h, x)``: along every
  coordinate ``j`` each stratum ``[i/M, (i+1)/M)`` holds exactly one point, ``u_j = (pi_j(i) +
  v_ij) / M`` with ``pi_j`` the permutation that sorts ``M`` uniforms (:func:`lhs_unit`); the
  cube is then mapped as for ``uniform`` (strata of ``omega_P``'s box per coordinate, of
  ``[0, tau]`` in ``h``). ``2 M (1 + n)`` uniforms.
- ``replay``: ``x`` of a state of the member's replay memory, drawn uniformly (as ``S_D`` is),
  plus a Gaussian jitter of standard deviation ``collocation_jitter`` times ``omega_P``'s width
  per coordinate (default 0.05), periodic coordinates wrapped, then **clipped** into
  ``omega_P`` (a fixed number of draws: not redrawn); ``h`` uniform as for ``uniform``
  (:func:`replay_points`). The points are taken from the memory as it is when the step's
  greedy pass runs (before the step's own transition is stored); while a member's memory is
  empty its points are the ``uniform`` ones of the same uniforms. ``M (1 + n) + M (1 + 2 n)``
  uniforms (the index, and Box--Muller pairs for the jitter).
- ``boundary``: a mixture (:func:`boundary_unit`): the first ``round(collocation_band_fraction
  M)`` points (default one half) lie in the **band**, the rest are ``uniform``. The band is the
  set of ``x`` in ``omega_P`` with ``x in C \\ T`` and

      min(d_C(x), -d_T(x)) <= k * r(x),   r(x) = max_a ( |f(x, a)|_2 dt + |sigma(x, a)|_F sqrt(dt) )

  (``d_C`` :meth:`System.signed_distance`, ``d_T`` :meth:`System.target_distance`, reach-avoid
  only; ``k = collocation_band_steps``, default 3): the states from which ``k`` steps of mean
  motion plus one standard deviation of noise per step can reach ``dC`` (or ``dT``), where the
  chain's value changes fastest and the discontinuity of the indicator matters. A band point
  is the first of ``collocation_band_candidates`` (default 16) uniform candidates ``(h, x)``
  whose ``x`` is in the band; where none of them is, the candidate with the smallest ratio
  ``min(d_C, -d_T) / r`` among those in ``C \\ T`` (and if none is in ``C \\ T``, the first
  candidate): a fixed number of draws per point, so no rejection loop. ``M (1 + n) + n_band
  (R - 1)(1 + n)`` uniforms.

``algorithm.weight_schedule`` (:func:`schedule_factor`): ``constant`` (the default) keeps the
physics weights (``lam``, and ``bellman_weight``) as they are; ``sigmoid`` multiplies them, for
member ``k`` at its update ``t`` (its updates before this one), by

    s(t) = 1 / (1 + exp(-(t - c) / w))

with ``c = weight_schedule_center`` (default 5000 updates) and ``w = weight_schedule_width``
(default 1000): a ramp from ~0 to 1 in the update count, the form of the authors' sigmoid
schedule (the data and boundary terms first, the physics later); ``c`` and ``w`` are ours to
tune, not the authors' values.
"""

from __future__ import annotations

import math

import torch

from pirl_cli.learn.rng import normals
from pirl_cli.systems.base import System

MODES = ("uniform", "lhs", "replay", "boundary")
SCHEDULES = ("constant", "sigmoid")


def extra_uniforms(mode: str, m: int, dim: int, n_band: int = 0, candidates: int = 1) -> int:
    """The uniforms a mode draws per step for ``m`` points of ``dim = 1 + n`` coordinates
    beyond the ``m * dim`` of ``uniform`` (appended to the row: the other blocks keep their
    place)."""
    if mode == "lhs":
        return m * dim
    if mode == "replay":
        return m * (1 + 2 * (dim - 1))
    if mode == "boundary":
        return n_band * (candidates - 1) * dim
    return 0


def n_band(m: int, fraction: float) -> int:
    """The band points of ``m`` (``boundary``): ``round(fraction m)``."""
    return int(round(fraction * m))


def lhs_unit(v: torch.Tensor, p: torch.Tensor) -> torch.Tensor:
    """A Latin hypercube in ``[0, 1]^d`` from uniforms ``v, p [..., M, d]``: along every
    coordinate ``j``, ``(pi_j(i) + v_ij) / M`` with ``pi_j = argsort(p[:, j])`` (a permutation
    of ``0..M-1`` whatever the draws, ties included: ``stable=True``). Clamped below 1
    (``(M - 1 + v) / M`` may round up to 1 in float32)."""
    M = v.shape[-2]
    perm = torch.argsort(p, dim=-2, stable=True).to(v.dtype)
    u = (perm + v) / M
    return torch.clamp(u, max=1.0)


def band_reach(system: System, x: torch.Tensor) -> torch.Tensor:
    """``r(x) = max_a ( |f(x, a)|_2 dt + |sigma(x, a)|_F sqrt(dt) )`` over the action set, the
    size of one step (module docstring); ``x [..., n]`` -> ``[...]``."""
    dt = system.dt
    acts = system.actions.to(x.dtype)
    best = None
    for a in range(acts.shape[0]):
        u = acts[a].expand(*x.shape[:-1], acts.shape[1])
        f = torch.linalg.vector_norm(system.drift(x, u), dim=-1)
        s = torch.linalg.matrix_norm(system.diffusion(x, u))
        r = f * dt + s * math.sqrt(dt)
        best = r if best is None else torch.maximum(best, r)
    return best


def band_ratio(system: System, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``(inside, ratio)``: ``x in C \\ T`` and ``min(d_C(x), -d_T(x)) / r(x)`` (the band is
    ``inside & ratio <= k``)."""
    d = system.signed_distance(x)
    inside = d > 0
    if system.reach:
        dT = system.target_distance(x)
        inside = inside & (dT < 0)
        d = torch.minimum(d, -dT)
    r = band_reach(system, x)
    ratio = d / torch.where(r > 0, r, torch.full_like(r, 1e-300 if x.dtype == torch.float64
                                                      else 1e-30))
    return inside, ratio


def in_band(system: System, x: torch.Tensor, steps: float) -> torch.Tensor:
    """Whether ``x`` lies in the band of ``steps`` steps (module docstring)."""
    inside, ratio = band_ratio(system, x)
    return inside & (ratio <= steps)


def boundary_unit(system: System, u: torch.Tensor, extra: torch.Tensor, nb: int, steps: float
                  ) -> torch.Tensor:
    """The ``boundary`` mixture in unit coordinates: ``u [..., M, 1 + n]`` the points' own
    uniforms, ``extra [..., nb, R - 1, 1 + n]`` the band points' further candidates. The first
    ``nb`` points become band points (module docstring), the others stay as they are."""
    if nb == 0:
        return u
    cand = torch.cat((u[..., :nb, :].unsqueeze(-2), extra), dim=-2)  # [..., nb, R, 1 + n]
    x = system.omega_P.from_unit(cand[..., 1:])
    inside, ratio = band_ratio(system, x)
    ok = inside & (ratio <= steps)
    R = cand.shape[-2]
    idx = torch.arange(R)
    # the first candidate in the band; else the closest (smallest ratio) inside C \ T; else 0
    first = torch.where(ok, idx, torch.full_like(idx, R)).amin(dim=-1)
    closest = torch.where(inside, ratio, torch.full_like(ratio, math.inf)).argmin(dim=-1)
    closest = torch.where(inside.any(dim=-1), closest, torch.zeros_like(closest))
    pick = torch.where(first < R, first, closest)
    chosen = torch.gather(cand, -2, pick[..., None, None].expand(*pick.shape, 1, cand.shape[-1]))
    return torch.cat((chosen.squeeze(-2), u[..., nb:, :]), dim=-2)


def unit_points(mode: str, system: System, u: torch.Tensor, extra: torch.Tensor | None, *,
                band_fraction: float = 0.5, band_steps: float = 3.0) -> torch.Tensor:
    """The unit-cube coordinates ``[..., M, 1 + n]`` of a chunk's points for the modes that do
    not depend on the replay memory (``uniform``, ``lhs``, ``boundary``; ``replay``: its
    ``uniform`` fallback): ``u [..., M, 1 + n]`` the points' uniforms, ``extra [..., E]`` the
    mode's further ones (:func:`extra_uniforms`)."""
    if mode == "lhs":
        return lhs_unit(u, extra.reshape(u.shape))
    if mode == "boundary":
        M, d = u.shape[-2], u.shape[-1]
        nb = n_band(M, band_fraction)
        if nb == 0:
            return u
        cand = (u.new_zeros(*u.shape[:-2], nb, 0, d) if extra is None
                else extra.reshape(*u.shape[:-2], nb, -1, d))
        return boundary_unit(system, u, cand, nb, band_steps)
    return u


def replay_draws(u_extra: torch.Tensor, m: int, n: int) -> tuple[torch.Tensor, torch.Tensor]:
    """``(index uniforms [..., M], jitter normals [..., M, n])`` of ``replay`` from its further
    uniforms ``[..., M (1 + 2 n)]``."""
    e = u_extra.reshape(*u_extra.shape[:-1], m, 1 + 2 * n)
    return e[..., 0], normals(e[..., 1:1 + n], e[..., 1 + n:])


def replay_points(system: System, states: torch.Tensor, size: torch.Tensor, idx_u: torch.Tensor,
                  xi: torch.Tensor, jitter: float, fallback_x: torch.Tensor) -> torch.Tensor:
    """``x [K, M, n]`` of ``replay``: member ``k``'s stored state ``floor(idx_u size_k)``
    (``states [K, capacity, n]``, its filled part ``size [K]``) plus ``jitter * width * xi``,
    periodic coordinates wrapped, clipped into ``omega_P``; ``fallback_x`` where a member's
    memory is empty."""
    lo = system.omega_P.lo.to(states.dtype)
    hi = system.omega_P.hi.to(states.dtype)
    idx = (idx_u * size.unsqueeze(-1).to(idx_u.dtype)).long()
    idx = torch.minimum(idx, (size - 1).clamp(min=0).unsqueeze(-1))
    rows = torch.arange(states.shape[0]).unsqueeze(-1)
    x = states[rows, idx] + (jitter * (hi - lo)) * xi
    x = system.wrap(x)
    x = torch.maximum(torch.minimum(x, hi), lo)
    return torch.where((size > 0)[:, None, None], x, fallback_x)


def schedule_factor(schedule: str, updates: torch.Tensor, center: float, width: float
                    ) -> torch.Tensor | None:
    """The physics weights' factor per member at its update count ``updates [K]`` (None:
    ``constant``): ``1 / (1 + exp(-(t - center) / width))`` (module docstring), float64."""
    if schedule == "constant":
        return None
    t = updates.to(torch.float64)
    return torch.sigmoid((t - float(center)) / float(width))
