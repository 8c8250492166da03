"""Periodic inputs as ``(cos, sin)`` (``network.periodic_inputs``, issue 20 item 2).

The encoding ``e = phi(s)`` (pirl_cli/learn/model.py's docstring) must be exactly the change of
inputs it claims in every path: the one-pass jet (:meth:`EnsembleMLP.reference_jet`) and the
fused workspace agree with ``torch.func`` derivatives of the encoded network (tangents
``J_phi t`` and the curvature ``H_phi[t, t]``), the hand-written reverse pass with autograd and
the naive double backward, at angles near ``+-pi``; ``psi = -pi`` and ``pi`` are one input (Q,
value, PDE residual and gradients); member k of an ensemble is its standalone run bit for bit;
and a dubins run with the encoding trains, resumes exactly and evaluates with it, while a saved
config without the key keeps the plain inputs.
"""

from __future__ import annotations

import math

import h5py
import numpy as np
import pytest
import torch
from conftest import make_cfg
from test_alignment import _block_starts
from test_derivatives import (
    ACTS,
    DT,
    TwistedNoise,
    _autograd_jet,
    _batch,
    _fused,
    _naive_loss,
    _reference_jet,
    _system,
    _workspace_pass,
)
from test_ensemble import _run, _same_records

from pirl_cli.config import with_defaults
from pirl_cli.jobs.critic import Critic
from pirl_cli.jobs.train import build_trainer, train
from pirl_cli.learn.inputs import InputMap, input_map_for
from pirl_cli.learn.layout import ALIGN
from pirl_cli.learn.losses import augmented_directions
from pirl_cli.learn.model import EnsembleMLP
from pirl_cli.learn.workspace import JetWorkspace

pytestmark = pytest.mark.filterwarnings("ignore:.*torch.jit.script.*:DeprecationWarning")

# input 2 (the test system's x2) periodic; with and without an affine map; two periodic inputs
MAPS = {
    "periodic": InputMap.identity(3, (2,)),
    "periodic_mapped": InputMap.from_bounds([0.0, -0.3, -4.0], [2.0, 0.1, 6.0], (2,)),
    "two_periodic": InputMap.identity(3, (1, 2)),
}


def _net(act: str, input_map: InputMap | None, K: int = 2, hidden=(7, 6, 5)) -> EnsembleMLP:
    gens = [torch.Generator().manual_seed(k) for k in range(K)]
    net = EnsembleMLP(3, list(hidden), 4, act, gens, dtype=DT, input_map=input_map)
    with torch.no_grad():  # larger weights than the default init: curvature matters
        net.theta.mul_(2.0)
    return net


def _angles_near_pi(bt: dict, cols=(2,)) -> dict:
    """The batch with the periodic inputs scaled onto ``[-pi, pi]`` and a few set to ``+-pi``
    and ``+-(pi - 1e-6)`` (the seam)."""
    seam = torch.tensor([-math.pi, math.pi, math.pi - 1e-6, -math.pi + 1e-6], dtype=DT)
    for key in ("s_D", "s_P", "s_B"):
        for c in cols:
            bt[key][..., c] *= math.pi
            n = min(len(seam), bt[key].shape[1])
            bt[key][:, :n, c] = seam[:n]
    return bt


def test_encoding_is_cos_and_sin_in_place():
    net = _net("tanh", MAPS["two_periodic"])
    assert net.sizes[0] == 5 and net.in_dim == 3
    s = torch.rand(2, 6, 3, dtype=DT) * 6 - 3
    e = net.encode(s)
    expect = torch.stack((s[..., 0], torch.cos(s[..., 1]), torch.cos(s[..., 2]),
                          torch.sin(s[..., 1]), torch.sin(s[..., 2])), dim=-1)
    assert torch.equal(e, expect)
    # the affine map acts on the encoded input: identity on the cos and sin columns
    enc = MAPS["periodic_mapped"].encoded()
    assert enc.shift.shape == (4,) and float(enc.shift[2]) == float(enc.shift[3]) == 0.0
    assert float(enc.scale[2]) == float(enc.scale[3]) == 1.0
    assert torch.equal(enc.scale[:2], MAPS["periodic_mapped"].scale[:2])
    with pytest.raises(ValueError, match="periodic"):
        EnsembleMLP(3, [4], 2, "tanh", [torch.Generator()], input_map=InputMap.identity(3, (3,)))


@pytest.mark.parametrize("act", ACTS)
@pytest.mark.parametrize("map_name", sorted(MAPS))
def test_jet_and_workspace_match_torch_func_near_pi(act, map_name):
    """Q, J f~ and sum_j sigma_j^T H sigma_j of the encoded network by torch.func (which
    differentiates through cos and sin) against the one-pass jet and the fused workspace."""
    cols = MAPS[map_name].periodic
    net, system = _net(act, MAPS[map_name]), _system()
    bt = _angles_near_pi(_batch(2, 3, 5, 2, system.num_actions), cols)
    s = bt["s_P"]
    v, dirs = augmented_directions(system, s, system.actions[bt["a_P"]])
    q_extra, q, d1, d2 = net.reference_jet(bt["s_D"], s, v, dirs)
    q_ref, d1_ref, d2_ref = _reference_jet(net, s, v, dirs)
    for got, ref in ((q, q_ref), (d1, d1_ref), (d2, d2_ref), (q_extra, net(bt["s_D"]))):
        assert torch.allclose(got, ref, atol=1e-12, rtol=1e-10)
    assert d2.abs().max() > 1e-3
    q_g, q_g_ref, q_D, wp = _workspace_pass(net, system, bt)
    assert torch.allclose(q_g, q_g_ref, atol=1e-12)
    assert torch.allclose(q_D, net(bt["s_D"]), atol=1e-12)
    assert torch.allclose(wp, d1_ref + 0.5 * d2_ref, atol=1e-12, rtol=1e-10)


def test_the_curvature_of_the_encoding_is_in_the_jet(monkeypatch):
    """Without the encoding's own second-order term ``H_phi[t, t]`` (only ``J_phi`` in the
    tangents) the jet's trace is measurably wrong: the test above sees that term."""
    net, system = _net("tanh", MAPS["periodic"]), _system()
    bt = _angles_near_pi(_batch(2, 3, 5, 2, system.num_actions))
    s = bt["s_P"]
    v, dirs = augmented_directions(system, s, system.actions[bt["a_P"]])
    _, d1_ref, d2_ref = _reference_jet(net, s, v, dirs)
    full = net.reference_encoding

    def first_order_only(*args):
        e, jv, jd, S0 = full(*args)
        return e, jv, jd, torch.zeros_like(S0)

    monkeypatch.setattr(net, "reference_encoding", first_order_only)
    _, _, d1, d2 = net.reference_jet(bt["s_D"], s, v, dirs)
    assert torch.allclose(d1, d1_ref, atol=1e-12)
    assert (d2 - d2_ref).abs().max() > 1e-3


@pytest.mark.parametrize("act", ACTS)
@pytest.mark.parametrize("with_pde", [True, False])
@pytest.mark.parametrize("boundary_all", [False, True])
def test_loss_and_gradient_match_autograd_and_naive_double_backward(act, with_pde,
                                                                    boundary_all):
    """The hand-written reverse pass with the encoding against autograd on the reference jet
    and the naive double backward (which differentiates through cos and sin itself)."""
    net, system = _net(act, MAPS["periodic_mapped"], K=3, hidden=(6, 5)), _system()
    bt = _angles_near_pi(_batch(3, 5, 4, 6, system.num_actions, seed=7))
    if boundary_all:
        bt["a_B"] = None
    lam, mu = 0.37, 1.3
    t, total, grad_ag = _autograd_jet(net, system, bt, lam, mu, with_pde)
    terms, grad = _fused(net, system, bt, lam, mu, with_pde)
    for i, key in enumerate(("data", "pde", "boundary")):
        assert torch.allclose(terms[:, i], t[key].detach(), atol=1e-13, rtol=1e-11), key
    scale = grad_ag.abs().max()
    assert scale > 1e-3
    assert torch.allclose(grad, grad_ag, atol=1e-11 * scale, rtol=0)
    naive = _naive_loss(net, system, bt, lam if with_pde else 0.0, mu)
    assert torch.allclose(grad, naive, atol=1e-11 * scale, rtol=0)


class PeriodicTwist(TwistedNoise):
    """The test system with ``x2`` an angle: drift and diffusion ``2 pi``-periodic in it."""

    def drift(self, x, u):
        x1, x2, uu = x[..., 0], x[..., 1], u[..., 0]
        return torch.stack((torch.sin(x2) - x1**3, x1 * torch.cos(x2) + uu), dim=-1)

    def diffusion(self, x, u):
        x1, x2, uu = x[..., 0], x[..., 1], u[..., 0]
        c, s = torch.cos(x2), torch.sin(x2)
        row1 = torch.stack((0.3 + 0.1 * x1, 0.2 * s, 0.05 * uu + 0.1), dim=-1)
        row2 = torch.stack((0.1 * c, 0.25 + 0.1 * uu * c, 0.15 * x1 * s), dim=-1)
        return torch.stack((row1, row2), dim=-2)


def _at_angle(bt: dict, angle: float) -> dict:
    out = {k: (v.clone() if isinstance(v, torch.Tensor) else v) for k, v in bt.items()}
    for key in ("s_D", "s_P", "s_B"):
        out[key][..., 2] = angle
    return out


@pytest.mark.parametrize("encoded", [True, False])
def test_minus_pi_and_pi_are_one_input(encoded):
    """Q, the value max_a Q, the PDE residual W_P and the loss gradient at psi = -pi equal
    those at psi = pi up to the rounding of sin(+-pi) (+-1.2e-16 in float64); without the
    encoding they differ (the test can fail). The system's drift and diffusion are periodic in
    the angle, as a periodic coordinate's are."""
    net = _net("tanh", MAPS["periodic"] if encoded else None)
    system = PeriodicTwist()
    system.actions = system.actions.to(DT)
    bt = _batch(2, 4, 5, 3, system.num_actions, seed=3)
    lo, hi = _at_angle(bt, -math.pi), _at_angle(bt, math.pi)
    q_lo, q_hi = net(lo["s_D"]), net(hi["s_D"])
    _, _, _, wp_lo = _workspace_pass(net, system, lo)
    _, _, _, wp_hi = _workspace_pass(net, system, hi)
    g_lo = _fused(net, system, lo, 0.5, 1.0)[1].clone()
    g_hi = _fused(net, system, hi, 0.5, 1.0)[1].clone()
    diffs = [(q_lo - q_hi).abs().max(), (q_lo.amax(-1) - q_hi.amax(-1)).abs().max(),
             (wp_lo - wp_hi).abs().max(), (g_lo - g_hi).abs().max() / g_hi.abs().max()]
    if encoded:
        assert max(float(d) for d in diffs) < 1e-13
    else:
        assert min(float(d) for d in diffs) > 1e-3


@pytest.mark.parametrize("sizes", [(64, 64, 64, 3), (7, 9, 13, 1), (33, 0, 50, 3)])
def test_every_new_buffer_keeps_member_blocks_aligned(sizes):
    """The encoded input and the cos/sin buffers: each member's block starts on a multiple of
    ALIGN elements, and the transcendental ones (cos, sin) hold whole aligned blocks."""
    n_B, n_P, n_D, w = sizes
    gens = [torch.Generator().manual_seed(k) for k in range(3)]
    net = EnsembleMLP(4, [32, 17], 5, "tanh", gens, input_map=InputMap.identity(4, (3,)))
    ws = JetWorkspace(net, n_B, n_P, n_D, w, with_pde=n_P > 0)
    tensors = [ws.layer_in[0], ws.layer_views[0].in_greedy, ws.layer_views[0].in_rest]
    for pv in ws._per:
        tensors += [pv.x_greedy, pv.cos_greedy, pv.sin_greedy, pv.x_data, pv.cos_data,
                    pv.sin_data]
        for t in (pv.x_greedy, pv.x_data):
            assert t.is_contiguous() and t[0].numel() % ALIGN == 0
    for t in tensors:
        assert t.untyped_storage().data_ptr() % 64 == 0
        assert all(s % ALIGN == 0 for s in _block_starts(t)), tuple(t.shape)


# --- runs ------------------------------------------------------------------------------------
SMALL = ("system=dubins", "network.hidden=[16,16]", "algorithm.batch_data=16",
         "algorithm.batch_pde=16", "algorithm.batch_boundary=16")


@pytest.mark.parametrize("algo", ["pirl", "td3_pirl"])
def test_ensemble_member_equals_standalone_run_with_the_encoding(algo):
    extra = [*SMALL, f"algorithm={algo}", "network.periodic_inputs=true",
             "network.normalize_inputs=true"]
    ens = _run(12, *extra, "num_seeds=3", "seed=5")
    assert ens.model.periodic == (3,) if algo == "pirl" else ens.critic.periodic == (3,)
    for k in (0, 2):
        solo = _run(12, *extra, "num_seeds=1", f"seed={5 + k}")
        assert _same_records(ens.records[k], solo.records[0])
        assert torch.equal(ens.theta[k], solo.theta[0])
        assert torch.equal(ens.theta_hat[k], solo.theta_hat[0])
    assert int(ens.updates.min()) > 0


BASE = ("progress=false", "checkpoint_every=1000", "algorithm.learning_starts=32",
        "algorithm.eps_decay=1e-2", "algorithm.eps_min=0.05", "tau_D=1.0", "num_seeds=2",
        *SMALL)


def _episodes(run):
    with h5py.File(run / "metrics.h5", "r") as f:
        return {c: f["episodes"][c][()] for c in f["episodes"]}


def test_a_periodic_run_resumes_exactly_and_evaluates_with_its_encoding(tmp_path):
    base = [*BASE, "network.periodic_inputs=true"]
    train(make_cfg(*base, "episodes=12"), tmp_path / "straight")
    train(make_cfg(*base, "episodes=6"), tmp_path / "first")
    ov = [f"resume={tmp_path / 'first' / 'checkpoint.h5'}", "episodes=12"]
    train(make_cfg(*ov), tmp_path / "resumed", overrides=ov)
    a, b = _episodes(tmp_path / "straight"), _episodes(tmp_path / "resumed")
    for c in a:
        np.testing.assert_array_equal(a[c], b[c], err_msg=c)
    critic = Critic.load(tmp_path / "straight" / "checkpoint.h5")
    assert critic.model.periodic == (3,) and critic.model.sizes[0] == 5
    # the evaluated value is periodic in psi: -pi and pi one input
    x = torch.rand(5, 3, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    x = (x * 2 - 1) * 1.5
    lo, hi = x.clone(), x.clone()
    lo[:, 2], hi[:, 2] = -math.pi, math.pi
    v_lo, v_hi = critic.value(1.0, lo.float()), critic.value(1.0, hi.float())
    # float32: sin(+-fl(pi)) = -+8.7e-8, so the two inputs differ by 1.7e-7 in sin psi
    assert torch.allclose(v_lo, v_hi, atol=1e-5)
    assert (v_lo - critic.value(1.0, x.float())).abs().max() > 1e-4  # psi matters


def test_a_config_without_the_key_keeps_the_plain_inputs():
    """with_defaults fills a saved config lacking network.periodic_inputs with false: the
    network it builds is the one of before the key (first layer 1 + n wide, no encoding)."""
    cfg = make_cfg(*SMALL)
    saved = with_defaults(cfg)
    del saved.network["periodic_inputs"]
    filled = with_defaults(saved)
    assert filled.network.periodic_inputs is False
    tr = build_trainer(filled)
    assert tr.model.periodic == () and tr.model.sizes[0] == 4
    system = tr.system
    assert input_map_for(system, 2.0, False, False, False) is None
    assert input_map_for(system, 2.0, False, False, True).periodic == (3,)
    assert input_map_for(system, 2.0, True, True, True).shift.shape == (5,)


def test_new_dubins_experiments_use_the_encoding():
    for exp in ("dubins", "dubins_reach"):
        assert make_cfg(f"+experiment={exp}").network.periodic_inputs is True
