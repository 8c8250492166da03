"""The three loss terms of Algorithm 1 (DESIGN 3), per ensemble member.

``L = L_D + lambda * L_P + mu * L_B``

- ``L_D``: mean squared TD error, target ``y = r`` for terminal ``s'``, else
  ``r + max_a Qhat(s', a)`` (undiscounted).
- ``L_P``: mean squared PDE residual (Theorem 1) at collocation points with the greedy action
  ``a*`` held constant (no gradient through the argmax):
  ``W_P = dQ/ds(s,a*) . f~(s,a*) + 1/2 tr[sigma~ sigma~^T d2Q/ds2(s,a*)]`` with
  ``f~ = [-1; f(x,a*)]`` and ``sigma~ = [0; sigma(x,a*)]``, the trace as the sum of the ``w``
  second directional derivatives along the columns of ``sigma~``.
- ``L_B``: mean squared boundary residual ``Q(s_m, a*_m) - l_eps(x_m)``.

Every function returns per-member values ``[K]`` so that the logged terms are raw and the caller
weights them (DeepReach style).
"""

from __future__ import annotations

import torch

from .model import EnsembleMLP
from .systems.base import System


def augmented_directions(
    system: System, s: torch.Tensor, u: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """``f~(s,u) = [-1; f(x,u)]`` ``[..., 1+n]`` and the columns of ``sigma~ = [0; sigma(x,u)]``
    as ``[..., w, 1+n]``."""
    x = s[..., 1:]
    f = system.drift(x, u)
    v = torch.cat((-torch.ones_like(f[..., :1]), f), dim=-1)
    sig = system.diffusion(x, u)  # [..., n, w]
    cols = sig.transpose(-1, -2)  # [..., w, n]
    dirs = torch.cat((torch.zeros_like(cols[..., :1]), cols), dim=-1)
    return v, dirs


def pde_residual(
    model: EnsembleMLP, system: System, s: torch.Tensor, a_star: torch.Tensor,
    s_extra: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``W_P(s)`` at ``s [K, B, 1+n]`` for greedy action indices ``a_star [K, B]``.

    Also returns ``Q`` at ``s_extra`` (and at ``s``), computed in the same pass.
    """
    u = system.actions.to(s)[a_star]  # the action *value* goes into the drift, not its index
    v, dirs = augmented_directions(system, s, u)
    if s_extra is None:
        s_extra = s[:, :0]
    q_extra, q, d1, d2 = model.jet(s_extra, s, v, dirs)
    idx = a_star.unsqueeze(-1)
    w_p = d1.gather(-1, idx).squeeze(-1) + 0.5 * d2.gather(-1, idx).squeeze(-1)
    return w_p, q_extra, q


def td_target(
    q_next: torch.Tensor, reward: torch.Tensor, done: torch.Tensor
) -> torch.Tensor:
    """``y = r + (1 - done) * max_a Qhat(s', a)``; ``q_next [K, B, A]`` from the target net."""
    return reward + (~done).to(reward.dtype) * q_next.max(dim=-1).values


def loss_terms(
    model: EnsembleMLP,
    system: System,
    *,
    s_D: torch.Tensor,
    a_D: torch.Tensor,
    y_D: torch.Tensor,
    s_P: torch.Tensor,
    a_P: torch.Tensor,
    s_B: torch.Tensor,
    a_B: torch.Tensor,
    target_B: torch.Tensor,
    with_pde: bool = True,
) -> dict[str, torch.Tensor]:
    """Raw per-member loss terms ``{"data", "pde", "boundary"}``, each ``[K]``.

    With ``with_pde=False`` (``lambda = 0`` for every member) the residual is not computed and
    ``pde`` is reported as 0; the data and boundary terms are then one plain forward pass.
    """
    E_D = s_D.shape[1]
    extra = torch.cat((s_D, s_B), dim=1)
    if with_pde:
        w_p, q_extra, _ = pde_residual(model, system, s_P, a_P, s_extra=extra)
        pde = (w_p**2).mean(dim=-1)
    else:
        q_extra = model(extra)
        pde = torch.zeros(s_D.shape[0], dtype=s_D.dtype)
    q_D = q_extra[:, :E_D].gather(-1, a_D.unsqueeze(-1)).squeeze(-1)
    q_B = q_extra[:, E_D:].gather(-1, a_B.unsqueeze(-1)).squeeze(-1)
    data = ((q_D - y_D) ** 2).mean(dim=-1)
    boundary = ((q_B - target_B) ** 2).mean(dim=-1)
    return {"data": data, "pde": pde, "boundary": boundary}
