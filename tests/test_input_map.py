"""Input normalisation folded into the first layer (``network.normalize_inputs``).

The map ``s' = (s - c) * r`` must be exactly the change of coordinates it claims, in every path:
the forward on raw ``s`` equals the unmapped network on ``s'``; the one-pass jet and the fused
workspace (primal, tangent and combined rows) agree with ``torch.func`` derivatives of the mapped
network; the hand-written reverse pass maps its gradients back through the fold as autograd and
the naive double backward do; and a run with the map trains, checkpoints and evaluates.
"""

from __future__ import annotations

import h5py
import numpy as np
import pytest
import torch
from conftest import make_cfg
from test_derivatives import (
    ACTS,
    DT,
    _autograd_jet,
    _batch,
    _fused,
    _naive_loss,
    _reference_jet,
    _system,
    _workspace_pass,
)

from pirl_cli.jobs.critic import Critic
from pirl_cli.jobs.train import train
from pirl_cli.learn.inputs import InputMap
from pirl_cli.learn.losses import augmented_directions
from pirl_cli.learn.model import EnsembleMLP
from pirl_cli.learn.workspace import JetWorkspace

pytestmark = pytest.mark.filterwarnings("ignore:.*torch.jit.script.*:DeprecationWarning")

# a map far from the identity: every coordinate shifted and scaled differently
MAP = InputMap.from_bounds([0.0, -0.3, -4.0], [2.0, 0.1, 6.0])


def _mapped_net(act: str, K: int = 2, hidden=(7, 6, 5), input_map=MAP) -> EnsembleMLP:
    gens = [torch.Generator().manual_seed(k) for k in range(K)]
    net = EnsembleMLP(3, list(hidden), 4, act, gens, dtype=DT, input_map=input_map)
    with torch.no_grad():
        net.theta.mul_(2.0)
    return net


def test_from_bounds_maps_the_box_onto_the_unit_cube():
    m = InputMap.from_bounds([0.0, -0.3, 1.0], [2.0, 0.1, 1.0])  # a degenerate last side
    lo = (torch.tensor([0.0, -0.3, 1.0], dtype=torch.float64) - m.shift) * m.scale
    hi = (torch.tensor([2.0, 0.1, 1.0], dtype=torch.float64) - m.shift) * m.scale
    assert torch.allclose(lo, torch.tensor([-1.0, -1.0, 0.0], dtype=torch.float64))
    assert torch.allclose(hi, torch.tensor([1.0, 1.0, 0.0], dtype=torch.float64))
    assert float(m.scale[2]) == 1.0


@pytest.mark.parametrize("act", ACTS)
def test_forward_is_the_plain_network_on_mapped_inputs(act):
    mapped, plain = _mapped_net(act), _mapped_net(act, input_map=None)
    assert torch.equal(mapped.theta, plain.theta)  # same parameters: the map is not a weight
    s = torch.rand(2, 9, 3, generator=torch.Generator().manual_seed(3), dtype=DT) * 4 - 2
    s_mapped = (s - MAP.shift) * MAP.scale
    assert torch.allclose(mapped(s), plain(s_mapped), atol=1e-12, rtol=1e-10)
    assert not torch.allclose(mapped(s), plain(s), atol=1e-3)  # the map does something


@pytest.mark.parametrize("act", ACTS)
def test_jet_and_workspace_match_torch_func_with_a_map(act):
    net, system = _mapped_net(act), _system()
    K, nD, nP, nB = 2, 3, 4, 2
    bt = _batch(K, nD, nP, nB, system.num_actions)
    u = system.actions[bt["a_P"]]
    v, dirs = augmented_directions(system, bt["s_P"], u)
    q_ref, d1_ref, d2_ref = _reference_jet(net, bt["s_P"], v, dirs)
    _, q, d1, d2 = net.reference_jet(bt["s_D"], bt["s_P"], v, dirs)
    assert torch.allclose(q, q_ref, atol=1e-12, rtol=1e-10)
    assert torch.allclose(d1, d1_ref, atol=1e-11, rtol=1e-10)
    assert torch.allclose(d2, d2_ref, atol=1e-10, rtol=1e-10)

    q_g, q_g_ref, q_D, wp = _workspace_pass(net, system, bt)
    assert torch.allclose(q_g, q_g_ref, atol=1e-12)
    assert torch.allclose(q_D, net(bt["s_D"]), atol=1e-12)
    assert torch.allclose(wp, d1_ref + 0.5 * d2_ref, atol=1e-10, rtol=1e-10)


@pytest.mark.parametrize("act", ACTS)
def test_reverse_pass_maps_gradients_back_through_the_fold(act):
    net, system = _mapped_net(act, K=3, hidden=(6, 5)), _system()
    bt = _batch(3, 5, 4, 6, system.num_actions, seed=7)
    lam, mu = 0.37, 1.3
    _, total, grad_ag = _autograd_jet(net, system, bt, lam, mu)
    terms, grad = _fused(net, system, bt, lam, mu)
    assert torch.allclose(terms[:, 3], total.detach(), atol=1e-12, rtol=1e-10)
    scale = grad_ag.abs().max()
    assert torch.allclose(grad, grad_ag, atol=1e-11 * scale, rtol=0)
    naive = _naive_loss(net, system, bt, lam, mu)
    assert torch.allclose(grad, naive, atol=1e-11 * scale, rtol=0)
    # the gradient is the mapped network's, not the plain one's
    plain = _mapped_net(act, K=3, hidden=(6, 5), input_map=None)
    _, grad_plain = _fused(plain, system, bt, lam, mu)
    assert (grad - grad_plain).abs().max() > 1e-3 * scale


def test_workspace_follows_in_place_parameter_steps():
    """The folded first layer is recomputed from theta on every pass (the optimiser steps in
    place, the cached views see it; a folded copy must too)."""
    net, system = _mapped_net("tanh"), _system()
    bt = _batch(2, 3, 4, 2, system.num_actions)
    ws = JetWorkspace(net, 2, 4, 3, system.noise_dim)
    ws.s_BP.copy_(torch.cat((bt["s_B"], bt["s_P"]), dim=1))
    theta = net.theta.detach()
    ws.greedy(theta)
    with torch.no_grad():
        net.theta.add_(0.05)
    q = ws.greedy(theta).clone()
    assert torch.allclose(q[:, :2], net(bt["s_B"]), atol=1e-12)


# --- a run with the map: trains, resumes exactly, and evaluation applies the same map --------
BASE = ("progress=false", "checkpoint_every=1000", "algorithm.learning_starts=32",
        "algorithm.eps_decay=1e-2", "algorithm.eps_min=0.05", "algorithm.lr_final=1e-5",
        "algorithm.lr_decay_episodes=20", "tau_D=1.0", "num_seeds=2")


def _episodes(run):
    with h5py.File(run / "metrics.h5", "r") as f:
        return {c: f["episodes"][c][()] for c in f["episodes"]}


@pytest.mark.parametrize("algo", ["pirl", "td3_pirl"])
def test_a_mapped_run_resumes_exactly_and_loads_with_its_map(tmp_path, algo):
    base = [*BASE, f"algorithm={algo}", "network.normalize_inputs=true"]
    train(make_cfg(*base, "episodes=16"), tmp_path / "straight")
    train(make_cfg(*base, "episodes=8"), tmp_path / "first")
    ov = [f"resume={tmp_path / 'first' / 'checkpoint.h5'}", "episodes=16"]
    train(make_cfg(*ov), tmp_path / "resumed", overrides=ov)
    a, b = _episodes(tmp_path / "straight"), _episodes(tmp_path / "resumed")
    for c in a:
        np.testing.assert_array_equal(a[c], b[c], err_msg=c)
    train(make_cfg(*BASE, f"algorithm={algo}", "episodes=16"), tmp_path / "plain")
    assert not np.array_equal(_episodes(tmp_path / "plain")["loss_total"], a["loss_total"])

    critic = Critic.load(tmp_path / "straight" / "checkpoint.h5")
    nets = [critic.model] if algo == "pirl" else [critic.critic, critic.actor]
    for net in nets:
        assert net.input_map is not None
        # [0, tau] x omega_P (the training sampling box) onto [-1, 1]^3
        box = critic.system.omega_P.bounds
        lo = torch.cat((torch.zeros(1, dtype=torch.float64), box[:, 0]))
        hi = torch.cat((torch.full((1,), 2.0, dtype=torch.float64), box[:, 1]))
        m = net.input_map
        assert torch.allclose((lo - m.shift[:3].double()) * m.scale[:3].double(),
                              -torch.ones(3, dtype=torch.float64))
        assert torch.allclose(((hi - m.shift[:3].double()) * m.scale[:3].double()),
                              torch.ones(3, dtype=torch.float64))
    # the loaded critic is the trained one: its value equals the network applied by hand to
    # the mapped inputs, and differs from the same weights without the map
    x = torch.rand(6, 2, generator=torch.Generator().manual_seed(0)) * 4 - 2
    v = critic.value(1.0, x)
    if algo == "pirl":
        net = critic.model
        s = torch.cat((torch.ones(6, 1), x), -1)
        s_mapped = (s - net.input_map.shift) * net.input_map.scale
        net.input_map, mapped = None, net.input_map
        by_hand = net(s_mapped.unsqueeze(0).expand(2, -1, -1)).max(-1).values
        unmapped = net(s.unsqueeze(0).expand(2, -1, -1)).max(-1).values
        net.input_map = mapped
        assert torch.allclose(v, by_hand, atol=1e-6)
        assert not torch.allclose(v, unmapped, atol=1e-3)
