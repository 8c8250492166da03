"""The PDE residual W_P against a Q-function in closed form (docs/design.md §1.2, pitfalls of
docs/design.md §6).

A network with one hidden tanh unit is ``Q_a(s) = c_a tanh(w.s + b) + d_a``; with
``t = tanh(w.s + b)`` its derivatives are by hand ``dQ/ds = c_a (1 - t^2) w`` and
``d2Q/ds2 = -2 c_a t (1 - t^2) w w^T``, so the residual is
``c (1-t^2) (-w_h + w_x.f(x,a)) + 1/2 * (-2 c t (1-t^2)) * sum_j (w_x.sigma_j)^2``.
"""

from __future__ import annotations

import torch

from pirl_cli.learn.losses import reference_pde_residual
from pirl_cli.learn.model import EnsembleMLP
from pirl_cli.systems import Beard


def _one_unit_net(w: torch.Tensor, b: float, c: torch.Tensor, d: torch.Tensor) -> EnsembleMLP:
    net = EnsembleMLP(3, [1], len(c), "tanh", [torch.Generator().manual_seed(0)],
                      dtype=torch.float64)
    with torch.no_grad():
        # the parts back to back, placed into the network's aligned layout
        net.theta.copy_(net.from_dense(
            torch.cat([w, torch.tensor([b], dtype=torch.float64), c, d])[None]))
    return net


def _hand_residual(system, s, a_idx, w, b, c):
    h_x = s[..., 1:]
    u = system.actions[a_idx]
    t = torch.tanh(s @ w + b)
    f = system.drift(h_x, u)
    grad_dir = -w[0] + (f * w[1:]).sum(-1)  # w . f~ with f~ = [-1, f]
    sig = system.diffusion(h_x, u)  # [B, n, w]
    quad = ((w[1:, None] * sig).sum(-2) ** 2).sum(-1)  # sum_j (w_x . sigma_j)^2
    ca = c[a_idx]
    return ca * (1 - t**2) * grad_dir + 0.5 * (-2 * ca * t * (1 - t**2)) * quad


def test_residual_matches_closed_form():
    system = Beard(sigma=0.3)
    system.actions = system.actions.double()
    w = torch.tensor([0.7, -0.4, 1.3], dtype=torch.float64)
    c = torch.tensor([0.5, -1.0, 2.0, 0.3, 1.1], dtype=torch.float64)
    d = torch.linspace(-0.2, 0.2, 5, dtype=torch.float64)
    b = 0.1
    net = _one_unit_net(w, b, c, d)
    g = torch.Generator().manual_seed(1)
    s = torch.rand(1, 50, 3, generator=g, dtype=torch.float64) * 2 - 1
    a = torch.randint(0, 5, (1, 50), generator=g)
    got, _, q = reference_pde_residual(net, system, s, a)
    want = _hand_residual(system, s[0], a[0], w, b, c)
    assert torch.allclose(got[0], want, atol=1e-6, rtol=0)
    # Q itself is the closed form too (no squashing of the output)
    q_want = c * torch.tanh(s[0] @ w + b)[:, None] + d
    assert torch.allclose(q[0], q_want, atol=1e-12)


def test_half_and_time_sign_are_pinned():
    """Dropping the 1/2 or flipping the sign of dQ/dh changes the residual measurably."""
    system = Beard(sigma=0.5)
    system.actions = system.actions.double()
    w = torch.tensor([0.9, 0.2, 1.5], dtype=torch.float64)
    c = torch.ones(5, dtype=torch.float64)
    d = torch.zeros(5, dtype=torch.float64)
    net = _one_unit_net(w, 0.4, c, d)
    s = torch.tensor([[[0.5, 0.3, 0.6]]], dtype=torch.float64)
    a = torch.tensor([[2]])
    got = reference_pde_residual(net, system, s, a)[0][0, 0].detach()
    t = torch.tanh(s[0, 0] @ w + 0.4)
    x = s[0, 0, 1:]
    f = system.drift(x, system.actions[2])
    first = (1 - t**2) * (-w[0] + (w[1:] * f).sum())
    second = -2 * t * (1 - t**2) * (system.sigma**2) * (w[1:] ** 2).sum()
    assert torch.isclose(got, first + 0.5 * second, atol=1e-9)
    assert abs(float(got - (first + second))) > 1e-3  # without the 1/2
    flipped = (1 - t**2) * (w[0] + (w[1:] * f).sum()) + 0.5 * second
    assert abs(float(got - flipped)) > 1e-3  # +dQ/dh instead of -dQ/dh


def test_action_value_not_index_in_drift():
    """The drift gets the action value u = actions[a], not the index a."""
    system = Beard(sigma=0.0)
    system.actions = system.actions.double()
    w = torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64)
    net = _one_unit_net(w, 0.0, torch.ones(5, dtype=torch.float64),
                        torch.zeros(5, dtype=torch.float64))
    s = torch.zeros(1, 1, 3, dtype=torch.float64)  # x = 0: dx2/dt = u
    for a, u in enumerate(system.actions[:, 0].tolist()):
        got = reference_pde_residual(net, system, s, torch.tensor([[a]]))[0]
        assert torch.isclose(got[0, 0], torch.tensor(u, dtype=torch.float64), atol=1e-12)


def test_td_target_plain_and_double():
    """``r + max_a Qhat(s', a)``; double DQN values the online network's argmax with Qhat;
    a terminal ``s'`` gives ``y = r`` in both."""
    from pirl_cli.learn.losses import td_target

    q_hat = torch.tensor([[[1.0, 5.0], [3.0, 2.0], [4.0, 7.0]]])
    q_on = torch.tensor([[[9.0, 0.0], [0.0, 9.0], [0.0, 1.0]]])
    r = torch.tensor([[0.0, 1.0, 1.0]])
    done = torch.tensor([[False, False, True]])
    assert td_target(q_hat, r, done).tolist() == [[5.0, 4.0, 1.0]]
    assert td_target(q_hat, r, done, q_on).tolist() == [[1.0, 3.0, 1.0]]
