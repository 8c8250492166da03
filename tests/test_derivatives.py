"""Exactness of the one-pass derivatives and of the hand-written reverse pass (docs/design.md §1.2,
6).

References are computed the slow, obvious way: ``torch.func`` Jacobians/Hessians per member and
point, and a naive autograd double backward (per-entry Hessian rows with ``create_graph``) for
the gradient of the loss w.r.t. the weights. All in float64 with a general diffusion: not
diagonal, state- and action-dependent, ``w = 3`` noise directions for ``n = 2`` states.
"""

from __future__ import annotations

import pytest
import torch
from torch.func import hessian, jacfwd

from pirl_cli.learn.losses import augmented_directions, fused_terms_and_grad, reference_loss_terms
from pirl_cli.learn.model import EnsembleMLP
from pirl_cli.learn.workspace import JetWorkspace
from pirl_cli.systems.base import System

# torch.func's functorch layer calls the deprecated torch.jit.script internally (torch 2.13)
pytestmark = pytest.mark.filterwarnings("ignore:.*torch.jit.script.*:DeprecationWarning")

DT = torch.float64
ACTS = ("tanh", "sin", "softplus")


class TwistedNoise(System):
    """``n = 2``, ``w = 3``: a nonlinear drift and a full, state- and action-dependent sigma."""

    state_dim = 2
    noise_dim = 3
    control_dim = 1

    def __init__(self):
        super().__init__("twisted", 0.1, [-1.0, 0.0, 0.5, 1.0], [[-1, 1], [-1, 1]],
                         [[-1, 1], [-0.9, 0.9]], [[[-1, 1], [1, 1]], [[-1, 1], [-1, -1]]])

    def drift(self, x, u):
        x1, x2, uu = x[..., 0], x[..., 1], u[..., 0]
        return torch.stack((torch.sin(x2) - x1**3, x1 * x2 + uu), dim=-1)

    def diffusion(self, x, u):
        x1, x2, uu = x[..., 0], x[..., 1], u[..., 0]
        row1 = torch.stack((0.3 + 0.1 * x1, 0.2 * x2, 0.05 * uu + 0.1), dim=-1)
        row2 = torch.stack((0.1 * torch.sin(x1), 0.25 + 0.1 * uu * x2, 0.15 * x1 * x2), dim=-1)
        return torch.stack((row1, row2), dim=-2)  # [..., 2, 3]

    def signed_distance(self, x):
        return 1.0 - x[..., 1].abs()


def _net(act: str, K: int = 2, hidden=(7, 6, 5), seed: int = 0) -> EnsembleMLP:
    gens = [torch.Generator().manual_seed(seed + k) for k in range(K)]
    net = EnsembleMLP(3, list(hidden), 4, act, gens, dtype=DT)
    with torch.no_grad():  # larger weights than the default init: curvature matters
        net.theta.mul_(2.0)
    return net


def _system() -> TwistedNoise:
    s = TwistedNoise()
    s.actions = s.actions.to(DT)
    return s


def _batch(K: int, nD: int, nP: int, nB: int, A: int, seed: int = 1):
    g = torch.Generator().manual_seed(seed)
    r = lambda *s: torch.rand(*s, generator=g, dtype=DT) * 2 - 1  # noqa: E731
    ri = lambda n: torch.randint(0, A, (K, n), generator=g)  # noqa: E731
    return dict(s_D=r(K, nD, 3), a_D=ri(nD), y_D=r(K, nD), s_P=r(K, nP, 3), a_P=ri(nP),
                s_B=r(K, nB, 3), a_B=ri(nB), target_B=(r(K, nB) > 0).to(DT))


def _member_q(net: EnsembleMLP, k: int):
    th = net.theta.detach()[k:k + 1]
    return lambda s: net(s.view(1, 1, -1), th).view(-1)  # [d] -> [A]


def _reference_jet(net, s, v, dirs):
    """Per member and point: Q, J v and sum_j dirs_j^T H dirs_j with torch.func."""
    K, B, _ = s.shape
    q, d1, d2 = [], [], []
    for k in range(K):
        f = _member_q(net, k)
        qk, d1k, d2k = [], [], []
        for b in range(B):
            J = jacfwd(f)(s[k, b])  # [A, d]
            H = hessian(f)(s[k, b])  # [A, d, d]
            qk.append(f(s[k, b]))
            d1k.append(J @ v[k, b])
            d2k.append(torch.einsum("jd,ade,je->a", dirs[k, b], H, dirs[k, b]))
        q.append(torch.stack(qk))
        d1.append(torch.stack(d1k))
        d2.append(torch.stack(d2k))
    return torch.stack(q), torch.stack(d1), torch.stack(d2)


@pytest.mark.parametrize("act", ACTS)
def test_jet_matches_torch_func(act):
    net, system = _net(act), _system()
    bt = _batch(2, 3, 5, 2, system.num_actions)
    s = bt["s_P"]
    v, dirs = augmented_directions(system, s, system.actions[bt["a_P"]])
    assert dirs.shape == (2, 5, 3, 3)
    q_extra, q, d1, d2 = net.reference_jet(bt["s_D"], s, v, dirs)
    q_ref, d1_ref, d2_ref = _reference_jet(net, s, v, dirs)
    assert torch.allclose(q, q_ref, atol=1e-12, rtol=1e-10)
    assert torch.allclose(q_extra, net(bt["s_D"]), atol=1e-12, rtol=1e-10)
    assert torch.allclose(d1, d1_ref, atol=1e-12, rtol=1e-10)
    assert torch.allclose(d2, d2_ref, atol=1e-12, rtol=1e-10)
    assert d2.abs().max() > 1e-3  # the second-order term is not trivially zero here


def _workspace_pass(net, system, bt):
    """The fused workspace's greedy and jet passes on a batch: ``(Q greedy, the same by the
    plain forward, Q(S_D), W_P)``."""
    from pirl_cli.learn.losses import residual_inputs

    K, nB = bt["s_B"].shape[:2]
    ws = JetWorkspace(net, nB, bt["s_P"].shape[1], bt["s_D"].shape[1], system.noise_dim)
    s_env = torch.rand(K, 3, dtype=DT)
    ws.s_BP.copy_(torch.cat((bt["s_B"], bt["s_P"]), dim=1))
    ws.s_env.copy_(s_env)
    theta = net.theta.detach()
    q_g = ws.greedy(theta).clone()
    q_g_ref = net(torch.cat((bt["s_B"], bt["s_P"], s_env[:, None]), 1))
    residual_inputs(ws, system, bt["s_P"], system.actions.to(DT)[bt["a_P"]])
    ws.s_D.copy_(bt["s_D"])
    q_D, wp = ws.jet(theta)
    return q_g, q_g_ref, q_D, wp


@pytest.mark.parametrize("act", ACTS)
def test_workspace_forward_matches_torch_func(act):
    """The training hot path: greedy Q, Q(S_D) and W_P = J f~ + 1/2 sum_j sigma_j^T H sigma_j."""
    net, system = _net(act), _system()
    K, nD, nP, nB = 2, 3, 4, 2
    bt = _batch(K, nD, nP, nB, system.num_actions)
    q_g, q_g_ref, q_D, wp = _workspace_pass(net, system, bt)
    assert torch.allclose(q_g, q_g_ref, atol=1e-12)
    u = system.actions[bt["a_P"]]
    v, dirs = augmented_directions(system, bt["s_P"], u)
    _, d1_ref, d2_ref = _reference_jet(net, bt["s_P"], v, dirs)
    assert torch.allclose(q_D, net(bt["s_D"]), atol=1e-12)
    assert torch.allclose(wp, d1_ref + 0.5 * d2_ref, atol=1e-12, rtol=1e-10)


# --- gradients w.r.t. the weights ---------------------------------------------------------
def _naive_loss(net, system, bt, lam, mu, detach_hessian=False):
    """The straightforward implementation: autograd for dQ/ds, then one autograd call per
    Hessian row (``create_graph=True``), per member; ``detach_hessian`` is the classic bug."""
    K = net.K
    total = 0.0
    for k in range(K):
        def q(s, th=net.theta[k:k + 1]):  # [B, d] -> [B, A]
            return net(s.unsqueeze(0), th)[0]

        # data and boundary
        qD = q(bt["s_D"][k]).gather(-1, bt["a_D"][k, :, None]).squeeze(-1)
        data = ((qD - bt["y_D"][k]) ** 2).mean()
        if bt["a_B"] is None:  # every action: mean over points and actions
            bound = ((q(bt["s_B"][k]) - bt["target_B"][k][:, None]) ** 2).mean()
        else:
            qB = q(bt["s_B"][k]).gather(-1, bt["a_B"][k, :, None]).squeeze(-1)
            bound = ((qB - bt["target_B"][k]) ** 2).mean()
        # PDE residual at the greedy action (a constant)
        s = bt["s_P"][k].clone().requires_grad_(True)
        qa = q(s).gather(-1, bt["a_P"][k, :, None]).squeeze(-1)
        (g,) = torch.autograd.grad(qa.sum(), s, create_graph=True)  # [B, d]
        rows = []
        for i in range(s.shape[1]):
            (hi,) = torch.autograd.grad(g[:, i].sum(), s, create_graph=True)
            rows.append(hi.detach() if detach_hessian else hi)
        H = torch.stack(rows, dim=1)  # [B, d, d]
        x = s[:, 1:].detach()
        u = system.actions[bt["a_P"][k]]
        f = torch.cat((-torch.ones(len(x), 1, dtype=DT), system.drift(x, u)), dim=-1)
        sig = torch.cat((torch.zeros(len(x), 1, system.noise_dim, dtype=DT),
                         system.diffusion(x, u)), dim=-2)  # [B, d, w]
        trace = torch.einsum("bdj,bde,bej->b", sig, H, sig)
        w_p = (g * f).sum(-1) + 0.5 * trace
        pde = (w_p**2).mean()
        total = total + data + lam * pde + mu * bound
    (grad,) = torch.autograd.grad(total, net.theta)
    return grad


def _fused(net, system, bt, lam, mu, with_pde=True):
    K, nB = net.K, bt["s_B"].shape[1]
    ws = JetWorkspace(net, nB, bt["s_P"].shape[1], bt["s_D"].shape[1], system.noise_dim, with_pde)
    ws.s_BP.copy_(torch.cat((bt["s_B"], bt["s_P"]), 1) if with_pde else bt["s_B"])
    ws.s_env.copy_(torch.zeros(K, 3, dtype=DT))
    theta = net.theta.detach()
    q_g = ws.greedy(theta)
    return fused_terms_and_grad(
        ws, system, theta, q_g[:, :nB], s_D=bt["s_D"], a_D=bt["a_D"], y_D=bt["y_D"],
        s_P=bt["s_P"], a_P=bt["a_P"], a_B=bt["a_B"], target_B=bt["target_B"], lam=lam, mu=mu)


def _autograd_jet(net, system, bt, lam, mu, with_pde=True):
    keys = ("s_D", "a_D", "y_D", "s_P", "a_P", "s_B", "a_B", "target_B")
    t = reference_loss_terms(net, system, **{k: bt[k] for k in keys}, with_pde=with_pde)
    total = t["data"] + lam * t["pde"] + mu * t["boundary"]
    (grad,) = torch.autograd.grad(total.sum(), net.theta)
    return t, total, grad


@pytest.mark.parametrize("act", ACTS)
def test_pde_gradient_matches_naive_double_backward(act):
    """d L_P / d theta: one-pass jet (autograd) == hand-written reverse == naive double
    backward, and a Hessian detached from the graph gives a measurably different gradient."""
    net, system = _net(act, K=2), _system()
    bt = _batch(2, 4, 6, 4, system.num_actions)
    # L_P alone: the difference of lam = 1 and lam = 0 (the other terms cancel exactly)
    naive = _naive_loss(net, system, bt, 1.0, 0.0) - _naive_loss(net, system, bt, 0.0, 0.0)
    _, _, ag1 = _autograd_jet(net, system, bt, 1.0, 0.0)
    _, _, ag0 = _autograd_jet(net, system, bt, 0.0, 0.0)
    fused1 = _fused(net, system, bt, 1.0, 0.0)[1].clone()
    fused0 = _fused(net, system, bt, 0.0, 0.0)[1].clone()
    scale = naive.abs().max()
    assert scale > 1e-3
    assert torch.allclose(ag1 - ag0, naive, atol=1e-11 * scale, rtol=0)
    assert torch.allclose(fused1 - fused0, naive, atol=1e-11 * scale, rtol=0)
    detached = (_naive_loss(net, system, bt, 1.0, 0.0, detach_hessian=True)
                - _naive_loss(net, system, bt, 0.0, 0.0, detach_hessian=True))
    assert (detached - naive).abs().max() > 1e-3 * scale


@pytest.mark.parametrize("act", ACTS)
@pytest.mark.parametrize("with_pde", [True, False])
@pytest.mark.parametrize("boundary_all", [False, True])
def test_full_loss_and_gradient_match_autograd(act, with_pde, boundary_all):
    """The hand-written reverse pass of L = L_D + lam L_P + mu L_B against autograd (and the
    naive double backward), per member, with the loss terms themselves; the boundary term at
    the greedy action (the paper) or over every action."""
    net, system = _net(act, K=3, hidden=(6, 5)), _system()
    bt = _batch(3, 5, 4, 6, system.num_actions, seed=7)
    if boundary_all:
        greedy_bound = _autograd_jet(net, system, bt, 0.37, 1.3, with_pde)[0]["boundary"]
        bt["a_B"] = None
    lam, mu = 0.37, 1.3
    t, total, grad_ag = _autograd_jet(net, system, bt, lam, mu, with_pde)
    terms, grad = _fused(net, system, bt, lam, mu, with_pde)
    for i, key in enumerate(("data", "pde", "boundary")):
        assert torch.allclose(terms[:, i], t[key].detach(), atol=1e-13, rtol=1e-11), key
    assert torch.allclose(terms[:, 3], total.detach(), atol=1e-13, rtol=1e-11)
    scale = grad_ag.abs().max()
    assert torch.allclose(grad, grad_ag, atol=1e-11 * scale, rtol=0)
    naive = _naive_loss(net, system, bt, lam if with_pde else 0.0, mu)
    assert torch.allclose(grad, naive, atol=1e-11 * scale, rtol=0)
    if not with_pde:
        assert torch.all(terms[:, 1] == 0)
    if boundary_all:  # a different term from the greedy-action one
        assert (t["boundary"] - greedy_bound).abs().min() > 1e-6


def test_members_are_independent_in_the_gradient():
    """Member k's gradient depends only on member k's weights and data."""
    net, system = _net("tanh", K=3), _system()
    bt = _batch(3, 4, 4, 4, system.num_actions)
    g_all = _fused(net, system, bt, 0.5, 1.0)[1].clone()
    with torch.no_grad():
        net.theta[1].add_(0.3)
    g_moved = _fused(net, system, bt, 0.5, 1.0)[1].clone()
    assert torch.equal(g_all[0], g_moved[0]) and torch.equal(g_all[2], g_moved[2])
    assert not torch.allclose(g_all[1], g_moved[1])
