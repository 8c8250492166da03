"""The augmented problem of Proposition 1 (DESIGN 1.1) and the PINN samplers (DESIGN 3).

State ``s = [h, x]`` with ``h`` the remaining time. The remaining time is kept as an integer
step count ``n`` (``h = n * dt``): ``2.0 - 20*0.1`` is not ``0.0`` in floating point.

Episode of data horizon ``tau_D`` (``N = tau_D / dt``, :func:`pirl_cli.config.whole_steps`):
``s_0 = (N, x_0)``; at ``s_k`` with ``n_k = N - k`` the agent acts, the next state is
``(n_k - 1, x_{k+1})``. The reward is a function of the current state,
``r(s) = 1[n == 0] * 1[s not absorbing]``, and
``q(s,a) = r(s) + E[v(s')]`` with ``v = 0`` on ``S_abs = {n < 0 or x not in C}``. Hence:

- a transition into an unsafe ``x_{k+1}`` is terminal, reward 0, no bootstrap;
- the transition out of ``n = 0`` (with ``x`` safe) carries reward 1 and is terminal
  (``h`` becomes negative);
- a safe episode checks exactly ``X_0..X_N`` (``N + 1`` states) and has ``N + 1`` transitions;
- a start ``X_0`` outside C is absorbing: one terminal transition with reward 0.
"""

from __future__ import annotations

import torch

from .systems.base import System


def transition(
    system: System, n: torch.Tensor, x: torch.Tensor, u: torch.Tensor, xi: torch.Tensor,
    x_safe: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """One step of the augmented chain from states ``(n, x)`` under control ``u``.

    Returns ``(reward, n_next, x_next, done)``: ``reward = 1[n == 0] 1[x in C]``, ``done`` when
    the next state is absorbing (``n == 0`` or ``x_next`` unsafe). ``x`` is safe, except where
    ``x_safe [..]`` (given for the first state of an episode: a start drawn from an
    ``Omega_D`` that reaches outside C) says it is not: such a state is absorbing with value 0,
    so its transition is terminal with reward 0, exactly as Monte Carlo counts an unsafe start.
    """
    last = n == 0
    x_next = system.step_euler(x, u, xi)
    n_next = n - 1
    done = last | ~system.is_safe(x_next)
    if x_safe is not None:
        last = last & x_safe
        done = done | ~x_safe
    reward = last.to(x.dtype)
    return reward, n_next, x_next, done


def shaped_reward(
    reward: torch.Tensor, x: torch.Tensor, done: torch.Tensor, c: float
) -> torch.Tensor:
    """Reward shaping baseline (DESIGN 3): ``r + c (1 - x2^2)`` on non-terminal transitions.

    Written for the paper's system (``x2`` is the constrained coordinate).
    """
    return reward + c * (1.0 - x[..., 1] ** 2) * (~done).to(x.dtype)


def to_input(n: torch.Tensor, x: torch.Tensor, dt: float) -> torch.Tensor:
    """Network input ``[h, x]`` with ``h = n * dt``."""
    return torch.cat(((n.to(x.dtype) * dt)[..., None], x), dim=-1)


# --- collocation samplers (DESIGN 3: S_P and S_B) -----------------------------------------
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
    """``S_B``: the terminal points at ``h = 0`` with ``x ~ U(Omega_P)`` (target ``l_eps(x)``),
    then the lateral-boundary points, ``h ~ U[0, tau]``, ``x ~ U(Omega_B)`` (target 0).

    ``lateral`` is the lateral fraction (DESIGN 3: one half, the default); ``floor((1 - lateral)
    M)`` points are terminal, the rest lateral (at 0.5 and odd ``M`` the extra one is lateral).
    ``u [..., M, 2 + n]`` uniforms; returns states ``[..., M, 1 + n]`` and targets ``[..., M]``.
    """
    m = u.shape[-2]
    n_term = int(m * (1.0 - lateral))
    ut, ul = u[..., :n_term, :], u[..., n_term:, :]
    n = system.state_dim
    x_t = system.omega_P.from_unit(ut[..., 1:1 + n])
    s_t = torch.cat((torch.zeros_like(x_t[..., :1]), x_t), dim=-1)
    x_l = system.omega_B.from_unit(ul[..., 1:2 + n])
    s_l = torch.cat((tau * ul[..., :1], x_l), dim=-1)
    target = torch.cat(
        (system.terminal_value(x_t, eps), torch.zeros_like(x_l[..., 0])), dim=-1
    )
    return torch.cat((s_t, s_l), dim=-2), target
