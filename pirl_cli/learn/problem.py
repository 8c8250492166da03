"""The augmented problem of Proposition 1 (docs/design.md §1.1, 9.1) and the PINN samplers
(docs/design.md §3).

State ``s = [h, x]`` with ``h`` the remaining time. The remaining time is kept as an integer
step count ``n`` (``h = n * dt``): ``2.0 - 20*0.1`` is not ``0.0`` in floating point.

Episode of data horizon ``tau_D`` (``N = tau_D / dt``, :func:`pirl_cli.config.whole_steps`):
``s_0 = (N, x_0)``; at ``s_k`` with ``n_k = N - k`` the agent acts, the next state is
``(n_k - 1, x_{k+1})``. ``q(s,a) = r + E[v(s')]`` with ``v = 0`` on absorbing states, and the
sparse reward is 1 exactly on the transition that ends an episode in *success*:

- safety (``Psi = P[X_0..X_N in C]``): the transition out of ``n = 0`` with ``x`` safe carries
  reward 1 and is terminal (``h`` becomes negative); a transition into an unsafe ``x_{k+1}``
  is terminal with reward 0. A safe episode checks exactly ``X_0..X_N`` (``N + 1`` states)
  and has ``N + 1`` transitions;
- reach-avoid (``P[exists k <= N: X_k in T and X_0..X_k in C]``): a transition into ``T``
  carries reward 1 and is terminal (``T`` is absorbing with value 1); leaving ``C`` is
  terminal with 0; the transition out of ``n = 0`` outside ``T`` is terminal with 0.

A start ``X_0`` that is already absorbing (outside C, or in T) is one terminal transition with
its value as the reward (0, or 1), exactly as Monte Carlo counts it.
"""

from __future__ import annotations

import torch

from pirl_cli.systems.base import System


def start_status(system: System, x0: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``(absorbed, value)`` of start states: whether ``x0`` is absorbing (outside C or in T)
    and, if so, its value ``1[x0 in T]``."""
    hit = system.in_target(x0)
    return ~system.is_safe(x0) | hit, hit


def transition(
    system: System, n: torch.Tensor, x: torch.Tensor, u: torch.Tensor, xi: torch.Tensor,
    start: tuple[torch.Tensor, torch.Tensor] | None = None,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """One step of the augmented chain from states ``(n, x)`` under control ``u``.

    Returns ``(success, n_next, x_next, done)``: ``done`` when the next state is absorbing,
    ``success`` when this terminal transition is a success (the sparse reward, module
    docstring). ``x`` is non-absorbing, except where ``start = (absorbed, value)``
    (:func:`start_status`, given for the first state of an episode) says otherwise: such a
    transition is terminal with success ``value``.
    """
    last = n == 0
    x_next = system.step_euler(x, u, xi)
    n_next = n - 1
    safe_next = system.is_safe(x_next)
    if system.reach:
        success = ~last & safe_next & system.in_target(x_next)
        done = last | ~safe_next | success
    else:
        success = last
        done = last | ~safe_next
    if start is not None:
        absorbed, value = start
        success = torch.where(absorbed, value, success)
        done = done | absorbed
    return success, n_next, x_next, done


def shaped_reward(reward: torch.Tensor, x: torch.Tensor, done: torch.Tensor, c: float,
                  system: System) -> torch.Tensor:
    """Reward shaping baseline (docs/design.md §3): ``r + c phi(x)`` on non-terminal transitions,
    with ``phi = system.shaping`` (:meth:`System.shaping`: a function of the signed distance to
    ``dC``; beard's is the paper's ``1 - x2^2``)."""
    return reward + c * system.shaping(x) * (~done).to(x.dtype)


def check_shaping(system: System) -> None:
    """A :class:`~pirl_cli.config.ConfigError` (one line) where ``algorithm.reward=shaped``
    has no meaning on ``system`` (reach-avoid): :meth:`System.check_shaping`."""
    from pirl_cli.errors import ConfigError

    try:
        system.check_shaping()
    except ValueError as exc:
        raise ConfigError(f"algorithm.reward=shaped is invalid: {exc}") from None


def to_input(n: torch.Tensor, x: torch.Tensor, dt: float) -> torch.Tensor:
    """Network input ``[h, x]`` with ``h = n * dt``."""
    return torch.cat(((n.to(x.dtype) * dt)[..., None], x), dim=-1)


def input_bounds(system: System, tau: float, control: bool = False
                 ) -> tuple[list[float], list[float]]:
    """The box the network's inputs are sampled from: ``[0, tau] x Omega_P`` (``x`` the
    control box for an actor-critic's ``Q([h, x, a])``), as ``(lo, hi)``; what
    ``network.normalize_inputs`` maps onto ``[-1, 1]`` (:class:`pirl_cli.learn.inputs.InputMap`)."""
    lo = [0.0, *system.omega_P.lo.tolist()]
    hi = [float(tau), *system.omega_P.hi.tolist()]
    if control:
        box = system.control_box
        lo += box[:, 0].tolist()
        hi += box[:, 1].tolist()
    return lo, hi


# --- collocation samplers (docs/design.md §3: S_P and S_B)
# -----------------------------------------
# Samplers take uniforms ``U[0,1)`` drawn by the caller from its own generator, so that every
# member of an ensemble consumes exactly the draws a standalone run would.

def pde_points(system: System, tau: float, u: torch.Tensor) -> torch.Tensor:
    """``s_l ~ U([0, tau] x Omega_P)`` from uniforms ``u [..., 1 + n]``."""
    h = tau * u[..., :1]
    x = system.omega_P.from_unit(u[..., 1:])
    return torch.cat((h, x), dim=-1)


def boundary_points(
    system: System, tau: float, u: torch.Tensor, eps: float = 0.0, lateral: float = 0.5
) -> tuple[torch.Tensor, torch.Tensor]:
    """``S_B``: the terminal points at ``h = 0`` with ``x ~ U(Omega_P)`` (target
    ``q([0, x]) = l_eps(x)``, or ``1[x in T]`` for reach-avoid), then the lateral points,
    ``h ~ U[0, tau]``: on ``dC`` (:meth:`System.lateral_points`, target 0) and, for
    reach-avoid, in ``T`` (:meth:`System.target_points`, target 1), half each when both exist.

    ``lateral`` is the lateral fraction (docs/design.md §3: one half, the default); ``floor((1 -
    lateral)
    M)`` points are terminal, the rest lateral (at 0.5 and odd ``M`` the extra one is lateral).
    ``u [..., M, 2 + n]`` uniforms; returns states ``[..., M, 1 + n]`` and targets ``[..., M]``.
    """
    m = u.shape[-2]
    n_term = int(m * (1.0 - lateral))
    ut, ul = u[..., :n_term, :], u[..., n_term:, :]
    n = system.state_dim
    x_t = system.omega_P.from_unit(ut[..., 1:1 + n])
    s_t = torch.cat((torch.zeros_like(x_t[..., :1]), x_t), dim=-1)
    parts, targets = [], []
    n_lat = m - n_term
    n_dc = n_lat if not system.reach else (n_lat // 2 if system.has_lateral else 0)
    if n_dc:
        uc = ul[..., :n_dc, :]
        parts.append(torch.cat((tau * uc[..., :1], system.lateral_points(uc[..., 1:2 + n])),
                               dim=-1))
        targets.append(torch.zeros_like(uc[..., 0]))
    if n_lat - n_dc:
        ug = ul[..., n_dc:, :]
        parts.append(torch.cat((tau * ug[..., :1], system.target_points(ug[..., 1:2 + n])),
                               dim=-1))
        targets.append(torch.ones_like(ug[..., 0]))
    target = torch.cat((system.terminal_value(x_t, eps), *targets), dim=-1)
    return torch.cat((s_t, *parts), dim=-2), target
