"""The three loss terms of Algorithm 1 (docs/design.md §3), per ensemble member.

``L = L_D + lambda * L_P + mu * L_B``

- ``L_D``: mean squared TD error, target ``y = r`` for terminal ``s'``, else
  ``r + max_a Qhat(s', a)`` (undiscounted).
- ``L_P``: mean squared PDE residual (Theorem 1) at collocation points with the greedy action
  ``a*`` held constant (no gradient through the argmax):
  ``W_P = dQ/ds(s,a*) . f~(s,a*) + 1/2 tr[sigma~ sigma~^T d2Q/ds2(s,a*)]`` with
  ``f~ = [-1; f(x,a*)]`` and ``sigma~ = [0; sigma(x,a*)]``, the trace as the sum of the ``w``
  second directional derivatives along the columns of ``sigma~``.
- ``L_B``: mean squared boundary residual ``Q(s_m, a*_m) - l_eps(x_m)`` (the paper), or, with
  ``a_B=None``, the mean over every action of ``Q(s_m, a) - l_eps(x_m)``. Both boundary sets
  are exact for every action of the discrete-time problem (Proposition 1): at ``h = 0`` the next
  state is absorbing, so ``q([0,x], a) = r = 1[x in C]`` whatever ``a``; a state on ``dC`` is
  outside the open safe set, hence absorbing with ``q = 0`` for every ``a``.

Every function returns per-member values ``[K]`` so that the logged terms are raw and the caller
weights them (DeepReach style).

Two implementations of the same mathematics: :func:`reference_loss_terms` (plain torch ops on
:meth:`EnsembleMLP.reference_jet`, differentiated by autograd: the reference) and
:func:`fused_terms_and_grad` (the training hot path: :class:`pirl_cli.learn.workspace.JetWorkspace`
with its
hand-written reverse pass; returns the terms and ``d L / d theta`` without autograd). The tests
pin them to each other and to a naive double-backward implementation.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from pirl_cli.learn.model import EnsembleMLP
from pirl_cli.systems.base import System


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


def reference_pde_residual(
    model: EnsembleMLP, system: System, s: torch.Tensor, a_star: torch.Tensor,
    s_extra: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``W_P(s)`` at ``s [K, B, 1+n]`` for greedy action indices ``a_star [K, B]``.

    Also returns ``Q`` at ``s_extra`` (and at ``s``), computed in the same pass. The reference
    implementation (autograd-differentiable): used by the tests only, which pin the training
    path (:func:`fused_terms_and_grad`) to it.
    """
    u = system.actions.to(s)[a_star]  # the action *value* goes into the drift, not its index
    v, dirs = augmented_directions(system, s, u)
    if s_extra is None:
        s_extra = s[:, :0]
    q_extra, q, d1, d2 = model.reference_jet(s_extra, s, v, dirs)
    idx = a_star.unsqueeze(-1)
    w_p = d1.gather(-1, idx).squeeze(-1) + 0.5 * d2.gather(-1, idx).squeeze(-1)
    return w_p, q_extra, q


def td_target(
    q_next: torch.Tensor, reward: torch.Tensor, done: torch.Tensor,
    q_next_online: torch.Tensor | None = None, clip: bool = False,
) -> torch.Tensor:
    """``y = r + (1 - done) * max_a Qhat(s', a)``; ``q_next [K, B, A]`` from the target net.

    With ``q_next_online`` (the online network at ``s'``) the double-DQN target
    ``r + Qhat(s', argmax_a Q(s', a))`` (van Hasselt et al. 2016): the online network picks the
    action, the target network values it, which removes the max's upward bias.
    ``clip`` (``algorithm.clip_targets``): the bootstrapped value clipped to ``[0, 1]``, the
    range of the probability it estimates; ``Q*`` is a fixed point of the clipped operator
    (``clip(Q*) = Q*``), and the max's upward bias cannot carry the estimate above 1.
    """
    if q_next_online is None:
        v_next = q_next.amax(dim=-1)
    else:
        v_next = q_next.gather(-1, q_next_online.argmax(dim=-1, keepdim=True)).squeeze(-1)
    if clip:
        v_next = v_next.clamp(0.0, 1.0)
    return torch.where(done, reward, reward + v_next)



def reference_loss_terms(
    model: EnsembleMLP,
    system: System,
    *,
    s_D: torch.Tensor,
    a_D: torch.Tensor,
    y_D: torch.Tensor,
    s_P: torch.Tensor,
    a_P: torch.Tensor,
    s_B: torch.Tensor,
    a_B: torch.Tensor | None,
    target_B: torch.Tensor,
    with_pde: bool = True,
) -> dict[str, torch.Tensor]:
    """Raw per-member loss terms ``{"data", "pde", "boundary"}``, each ``[K]``.

    The reference implementation, differentiated by autograd: used by the tests only (training
    runs :func:`fused_terms_and_grad`, which the tests pin to this).

    ``a_B=None`` imposes the boundary condition on every action (mean over points and actions).

    With ``with_pde=False`` (``lambda = 0`` for every member) the residual is not computed and
    ``pde`` is reported as 0; the data and boundary terms are then one plain forward pass.
    """
    E_D = s_D.shape[1]
    extra = torch.cat((s_D, s_B), dim=1)
    if with_pde:
        w_p, q_extra, _ = reference_pde_residual(model, system, s_P, a_P, s_extra=extra)
        pde = (w_p**2).mean(dim=-1)
    else:
        q_extra = model(extra)
        pde = torch.zeros(s_D.shape[0], dtype=s_D.dtype)
    q_D = q_extra[:, :E_D].gather(-1, a_D.unsqueeze(-1)).squeeze(-1)
    data = ((q_D - y_D) ** 2).mean(dim=-1)
    if a_B is None:
        boundary = ((q_extra[:, E_D:] - target_B.unsqueeze(-1)) ** 2).mean(dim=(-1, -2))
    else:
        q_B = q_extra[:, E_D:].gather(-1, a_B.unsqueeze(-1)).squeeze(-1)
        boundary = ((q_B - target_B) ** 2).mean(dim=-1)
    return {"data": data, "pde": pde, "boundary": boundary}


def residual_inputs(ws, system: System, s_P: torch.Tensor, u_P: torch.Tensor) -> None:
    """Write ``f~(s, a*) = [-1; f; 0]`` and the columns of ``sigma~(s, a*) = [0; sigma; 0]``
    into the workspace's tangent rows, for the controls ``u_P [K, n_P, m]`` (values, not
    indices). The ``h`` components are the constants -1 and 0; an input that is not a state
    coordinate (the action of an actor-critic's ``Q([h, x, a])``) has tangent 0: the PDE is
    in ``s = [h, x]`` with ``a* `` held constant."""
    _loss_buffers(ws, system, s_P.dtype)  # sets the constant components once
    n = system.state_dim
    x = s_P[..., 1:1 + n]
    ws.v[..., 1:1 + n] = system.drift(x, u_P)
    ws.dirs[..., 1:1 + n] = system.diffusion(x, u_P).transpose(-1, -2)


@dataclass
class BellmanBlock:
    """The Bellman term's rows (docs/design.md §9.4, :mod:`pirl_cli.learn.bellman`): the last
    ``B`` of the workspace's boundary rows hold its collocation states, whose ``Q`` the greedy
    pass computed; ``y [K, B, A]`` the targets (no gradient), ``valid [K, B]`` where the
    residual is imposed, ``weight`` its loss weight. :func:`fused_terms_and_grad` writes the raw
    term (the mean over points and actions of the squared residual, masked points counting as
    0) into ``term [K]``."""

    y: torch.Tensor
    valid: torch.Tensor
    weight: float | torch.Tensor
    term: torch.Tensor | None = None
    # the leading output columns the term reads (None: every one, DQN's actions); an
    # actor-critic's Q([h, x, a]) reads column 0 (its spare column gets no residual)
    columns: int | None = None


class _LossBuffers:
    def __init__(self, ws, system: System, dtype: torch.dtype, n_bellman: int = 0):
        K, nD, nB, nP = ws.K, ws.n_D, ws.n_B - n_bellman, ws.nc
        self.system = system
        self.n_bellman = n_bellman
        self.actions = system.actions.to(dtype)
        ws.v[..., 0] = -1.0
        ws.dirs[..., 0] = 0.0
        # residuals of the three terms side by side: [data (nD) | pde (nP) | boundary (nB)]
        self.r = torch.zeros(K, nD + nP + nB, dtype=dtype)
        self.r2 = torch.zeros_like(self.r)
        self.g = torch.zeros_like(self.r)
        self.parts = (self.r[:, :nD], self.r[:, nD:nD + nP], self.r[:, nD + nP:])
        self.parts_u = tuple(p.unsqueeze(-1) for p in self.parts)
        self.terms = torch.zeros(K, 4, dtype=dtype)
        self.term_cols = [self.terms[:, i] for i in range(4)]
        self.tmp = torch.zeros(K, dtype=dtype)
        self.sq = (self.r2[:, :nD], self.r2[:, nD:nD + nP], self.r2[:, nD + nP:])
        self.gparts = tuple(p.unsqueeze(-1) for p in
                            (self.g[:, :nD], self.g[:, nD:nD + nP], self.g[:, nD + nP:]))
        self.key = None
        self.rB_all = self.rB_all_sq = None  # boundary residual over every action (a_B=None)


def _loss_buffers(ws, system: System, dtype: torch.dtype, n_bellman: int = 0) -> _LossBuffers:
    lb = getattr(ws, "_loss_buffers", None)
    if lb is None or lb.system is not system or lb.n_bellman != n_bellman:
        lb = ws._loss_buffers = _LossBuffers(ws, system, dtype, n_bellman)
    return lb


def fused_terms_and_grad(
    ws, system: System, theta: torch.Tensor, q_B: torch.Tensor, *,
    s_D: torch.Tensor, a_D: torch.Tensor, y_D: torch.Tensor,
    s_P: torch.Tensor | None, a_P: torch.Tensor | None,
    a_B: torch.Tensor | None, target_B: torch.Tensor,
    lam: float | torch.Tensor, mu: float, u_P: torch.Tensor | None = None,
    bellman: BellmanBlock | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """The hand-differentiated hot path of :func:`reference_loss_terms` (same mathematics).

    ``ws`` is a :class:`pirl_cli.learn.workspace.JetWorkspace` on which
    :meth:`~JetWorkspace.greedy` has
    just run at ``theta`` with ``S_B`` (and ``S_P``) as its inputs; ``q_B`` is its ``Q`` at
    ``S_B``. Returns ``(terms [K, 4], grad [K, P])``: the raw ``data``, ``pde``, ``boundary``
    terms and ``total = data + lam pde + mu boundary`` (``+ weight bellman`` with ``bellman``)
    per member, and
    ``d total_k / d theta_k`` (both buffers of the workspace, overwritten by the next call).
    ``a_B=None`` imposes the boundary condition on every action, as in :func:`reference_loss_terms`.
    ``u_P`` (an actor-critic's ``a* = pi(s_P)``, values ``[K, n_P, m]``) replaces the greedy
    indices ``a_P`` as the control of the residual; ``a_P`` then only selects the output
    (a single-output critic: zeros).

    ``lam`` may be a tensor ``[K]``, one PDE weight per member (a weight schedule in each
    member's update count, :mod:`pirl_cli.learn.collocation`).

    ``bellman`` (:class:`BellmanBlock`): the model-based Bellman term on the last ``B`` boundary
    rows of the workspace (``q_B`` then holds ``Q`` at all ``n_B + B`` rows), added to ``total``
    with its weight; its raw value goes to ``bellman.term``. It is first-order: its gradient
    enters the reverse pass as output-gradients at those rows, on every action.
    """
    dtype = s_D.dtype
    n_bel = 0 if bellman is None else int(bellman.y.shape[1])
    lb = _loss_buffers(ws, system, dtype, n_bel)
    nD, nB, nP = ws.n_D, ws.n_B - n_bel, ws.nc
    if n_bel:
        q_B, q_bel = q_B[:, :nB], q_B[:, nB:]
    if isinstance(lam, torch.Tensor):  # one weight per member (algorithm.weight_schedule)
        lb.key = None
        lamk = lam.to(dtype)
        coef = torch.empty(lamk.shape[0], nD + nP + nB, dtype=dtype)
        coef[:, :nD] = 2.0 / nD
        coef[:, nD:nD + nP] = (lamk * 2.0 / max(nP, 1)).unsqueeze(-1)
        coef[:, nD + nP:] = 2.0 * mu / nB
        lb.coef, lb.lam, lb.mu = coef, lamk, torch.tensor(mu, dtype=dtype)
    elif lb.key != (key := (float(lam), float(mu))):  # d/dr of mean(r^2) = 2 r / n, weighted
        lb.key = key
        lb.coef = torch.cat([torch.full((n,), c, dtype=dtype) for n, c in
                             ((nD, 2.0 / nD), (nP, 2.0 * lam / max(nP, 1)), (nB, 2.0 * mu / nB))])
        lb.lam, lb.mu = torch.tensor(lam, dtype=dtype), torch.tensor(mu, dtype=dtype)
    ws.s_D.copy_(s_D)
    if nP:
        residual_inputs(ws, system, s_P, lb.actions[a_P] if u_P is None else u_P)
    q_D_all, wp_all = ws.jet(theta)
    rD, rP, rB = lb.parts
    rD_u, rP_u, rB_u = lb.parts_u
    a_D_u = a_D.unsqueeze(-1)
    torch.gather(q_D_all, -1, a_D_u, out=rD_u)
    rD.sub_(y_D)
    if a_B is None:  # every action: the residual [K, nB, A] is kept apart from lb.r
        a_B_u = None
        rB.zero_()
        if lb.rB_all is None or lb.rB_all.shape != q_B.shape:
            lb.rB_all, lb.rB_all_sq = torch.empty_like(q_B), torch.empty_like(q_B)
        rB_all = torch.sub(q_B, target_B.unsqueeze(-1), out=lb.rB_all)
    else:
        a_B_u = ws.unsq(a_B)
        torch.gather(q_B, -1, a_B_u, out=rB_u)
        rB.sub_(target_B)
    a_P_u = ws.unsq(a_P) if nP else None
    if nP:
        torch.gather(wp_all, -1, a_P_u, out=rP_u)
    torch.mul(lb.r, lb.r, out=lb.r2)
    terms, cols = lb.terms, lb.term_cols
    for i, sq in enumerate(lb.sq):
        if sq.shape[1]:
            torch.mean(sq, dim=-1, out=cols[i])
        else:
            cols[i].zero_()
    if a_B_u is None:
        torch.mean(torch.mul(rB_all, rB_all, out=lb.rB_all_sq), dim=(-1, -2), out=cols[2])
    # total = data + lam pde + mu boundary by separate elementwise products and sums (each
    # rounded once, as IEEE prescribes): a matrix-vector product (torch.mv) rounds differently
    # for different K, and a member must not depend on K
    torch.mul(cols[1], lb.lam, out=cols[3])
    cols[3].add_(cols[0])
    cols[3].add_(torch.mul(cols[2], lb.mu, out=lb.tmp))
    torch.mul(lb.r, lb.coef, out=lb.g)
    gD, gP, gB = lb.gparts
    if a_B_u is None:
        gB = rB_all.mul_(2.0 * mu / rB_all[0].numel())
    if n_bel:
        gB, a_B_u = _bellman_part(bellman, q_bel, gB, a_B_u, cols[3])
    grad = ws.backward(theta, a_B_u, gB, a_D_u, gD, a_P_u, gP)
    return terms, grad


def _bellman_part(bellman: BellmanBlock, q_bel: torch.Tensor, gB: torch.Tensor,
                  a_B_u: torch.Tensor | None, total: torch.Tensor) -> tuple[torch.Tensor, None]:
    """The Bellman term of :func:`fused_terms_and_grad`: its raw value into ``bellman.term``,
    its weighted value added to ``total``, and the output-gradient of every boundary row
    (``[K, n_B + B, A]``: the boundary rows' own, scattered onto their action where the
    boundary condition is on ``a*`` only, then the Bellman rows')."""
    q_read = q_bel if bellman.columns is None else q_bel[..., :bellman.columns]
    r = torch.where(bellman.valid.unsqueeze(-1), q_read - bellman.y, torch.zeros_like(q_read))
    term = (r * r).mean(dim=(-1, -2))
    bellman.term = term
    weight = bellman.weight  # a float, or one per member [K] (algorithm.weight_schedule)
    total.add_(term * weight)
    if isinstance(weight, torch.Tensor):
        weight = weight.to(r.dtype)[:, None, None]
    K, nB = gB.shape[0], gB.shape[1]
    g = torch.zeros(K, nB + q_bel.shape[1], q_bel.shape[2], dtype=q_bel.dtype)
    if a_B_u is None:
        g[:, :nB] = gB
    else:
        g[:, :nB].scatter_(2, a_B_u, gB.reshape(a_B_u.shape))
    g[:, nB:, :r.shape[2]] = r * (2.0 * weight / r[0].numel())
    return g, None

