"""The Monte Carlo's fast policy forward (issue 22 item 3): ``tanh`` as ``2 sigmoid(2 z) - 1``
(:func:`pirl_cli.learn.activations.tanh_inplace`) for the simulated policies only, and the lockstep
simulation that skips members whose paths have all ended.

- the fast tanh is within 1.8e-7 of ``torch.tanh`` (float32) and the training forward is
  untouched by it;
- the fast greedy policy picks the exact forward's action except where two actions' Q are within
  a few 1e-7 of each other;
- handing the simulation only the streams with rows left changes no number;
- ``policy_forward`` is recorded in ``evaluation.h5`` and a bad value is one line.
"""

from __future__ import annotations

import h5py
import numpy as np
import pytest
import torch
from conftest import invoke_cli, make_cfg

from pirl_cli.jobs.critic import Critic
from pirl_cli.jobs.train import train
from pirl_cli.learn.activations import ACTIVATIONS, tanh_inplace
from pirl_cli.learn.inputs import InputMap
from pirl_cli.learn.model import EnsembleMLP
from pirl_cli.learn.rng import derived_generator
from pirl_cli.truth import montecarlo as mc


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    d = tmp_path_factory.mktemp("fast")
    train(make_cfg("progress=false", "num_seeds=3", "seed=11", "episodes=8", "tau=0.5",
                   "tau_D=0.5"), d)
    return d / "checkpoint.h5"


@pytest.mark.parametrize("dtype,tol", [(torch.float32, 1.8e-7), (torch.float64, 5e-16)])
def test_fast_tanh_is_tanh(dtype, tol):
    z = torch.cat((torch.linspace(-30, 30, 200001, dtype=dtype),
                   torch.randn(100000, generator=torch.Generator().manual_seed(0), dtype=dtype)))
    want = torch.tanh(z.double())
    buf = z.clone()
    got = tanh_inplace(buf)
    assert got.data_ptr() == buf.data_ptr()  # in place
    err = (got.double() - want).abs().max().item()
    assert err <= tol
    assert bool((got.abs() <= 1).all())  # no value outside [-1, 1]
    assert ACTIVATIONS["tanh"].fast is tanh_inplace


def test_training_forward_is_untouched():
    """``fast=False`` (every training path's default) is the torch.tanh forward bit for bit."""
    m = EnsembleMLP(3, [16, 16], 4, "tanh", [torch.Generator().manual_seed(k) for k in range(2)])
    s = torch.randn(2, 37, 3, generator=torch.Generator().manual_seed(1))
    a = s
    for i, (w, b) in enumerate(m.layers()):
        a = torch.baddbmm(b, torch.cat((a, a.new_zeros(2, 11, a.shape[-1])), 1)
                          if a.shape[1] == 37 else a, w)
        if i < m.num_layers - 1:
            a = torch.tanh(a)
    with torch.no_grad():
        assert torch.equal(m(s), a[:, :37].detach())
        fast = m(s, None, True)
    assert not torch.equal(fast, m(s).detach())  # another rounding ...
    assert (fast - m(s).detach()).abs().max().item() < 1e-5  # ... of the same function


def test_fast_greedy_differs_only_at_near_ties(run):
    critic = Critic.load(run)
    g = torch.Generator().manual_seed(2)
    box = critic.system.omega_P
    x = box.from_unit(torch.rand(20000, box.dim, generator=g, dtype=torch.float64))
    n = torch.randint(0, 6, (20000,), generator=g)
    for k in (0, "ensemble"):
        fast = critic.policy(k, "fast")(n, x)
        exact = critic.policy(k, "exact")(n, x)
        flipped = (fast != exact).any(-1)
        h = n.to(critic.dtype) * critic.system.dt
        q = critic._q_h(h, x, critic.model.theta if k == "ensemble"
                        else critic.model.theta[k:k + 1]).mean(0)
        top2 = q.topk(2, dim=-1).values
        near = (top2[:, 0] - top2[:, 1]) < 1e-5
        assert bool((~flipped | near).all())  # a flip only where the two best are near-tied
        assert flipped.float().mean().item() < 1e-3


def test_actions_first_output_is_the_same_numbers(run):
    """``forward_fast_t`` is the fast forward's ``Q`` with the actions first, bit for bit, and
    the greedy policies read from it pick what ``argmax(-1)`` of the ``[K, B, A]`` layout picks
    (members and the members' mean), so no Monte Carlo stream moves."""
    critic = Critic.load(run)
    g = torch.Generator().manual_seed(4)
    s = torch.randn(critic.K, 1001, 1 + critic.system.state_dim, generator=g)
    with torch.no_grad():
        q = critic.model(s, None, True)  # [K, B, A]
        qt = critic.model.forward_fast_t(s)  # [K, A, B]
    assert qt.shape == (critic.K, q.shape[2], 1001)
    assert torch.equal(qt.transpose(1, 2), q)
    acts = critic.system.actions.to(q.dtype)
    assert torch.equal(critic._greedy(s, None, True), acts[q.argmax(-1)])
    assert torch.equal(critic._greedy(s, None, True, mean=True), acts[q.mean(0).argmax(-1)])


def test_argmax_rows_is_argmax_with_its_ties():
    from pirl_cli.jobs.critic import argmax_rows

    g = torch.Generator().manual_seed(5)
    qt = torch.randint(0, 4, (3, 5, 777), generator=g).float()  # many ties
    assert torch.equal(argmax_rows(qt), qt.argmax(-2))
    qt = torch.randn(2, 7, 100, generator=g)
    assert torch.equal(argmax_rows(qt), qt.argmax(-2))


def test_only_streams_with_rows_are_handed_over(run):
    """A streams-capable policy (given only the members with rows left) and the same policy
    without that ability (given every member, padded) give the same numbers."""
    critic = Critic.load(run)
    es = critic.system.eval_set("eval10")
    pol = critic.members_policy()
    calls = []

    def counting(n_rem, x, streams):
        calls.append(int(streams.numel()))
        return pol(n_rem, x, streams)

    counting.streams = True

    def plain(n_rem, x):  # no ``streams`` attribute: always all members
        return pol(n_rem, x)

    kw = dict(batch_size=500, chunk=96, dtype=torch.float64)
    gens = lambda: [derived_generator("mc", 0, "member", s, "sub") for s in critic.seeds]  # noqa: E731
    a = mc.safety_probabilities(critic.system, counting, es.starts, 5, 30, generators=gens(),
                                **kw)
    b = mc.safety_probabilities(critic.system, plain, es.starts, 5, 30, generators=gens(), **kw)
    for (pa, sa), (pb, sb) in zip(a, b, strict=True):
        np.testing.assert_array_equal(pa, pb)
        np.testing.assert_array_equal(sa, sb)
    assert min(calls) < critic.K  # some blocks had members without rows: they were skipped


def test_policy_forward_recorded_and_validated(run):
    from pirl_cli.jobs.evaluate import evaluate_checkpoint

    evaluate_checkpoint(run, paths=3, paths_policy=1, exact=False, policy_forward="exact")
    with h5py.File(run.with_name("evaluation.h5")) as f:
        assert f.attrs["policy_forward"] == "exact"
    res = invoke_cli("evaluate", str(run), "policy_forward=float16")
    assert res.returncode != 0
    assert "policy_forward='float16' is invalid" in res.stderr + res.stdout
    assert "Traceback" not in res.stderr + res.stdout


def test_mc_noise_recorded_and_validated(run, tmp_path):
    """``mc_noise`` (the dtype the Monte Carlo's noise is drawn in): recorded in evaluation.h5,
    another stream than the default's, and a bad value is one line on evaluate and
    montecarlo."""
    from pirl_cli.jobs.evaluate import evaluate_checkpoint

    kw = dict(paths=20, paths_policy=5, exact=False)
    a = evaluate_checkpoint(run, **kw)
    with h5py.File(run.with_name("evaluation.h5")) as f:
        assert f.attrs["mc_noise"] == "float32"
    b = evaluate_checkpoint(run, mc_noise="float64", **kw)
    with h5py.File(run.with_name("evaluation.h5")) as f:
        assert f.attrs["mc_noise"] == "float64"
    assert a["members"][0]["policy_mc_mean"] != b["members"][0]["policy_mc_mean"]
    for args in (("evaluate", str(run), "mc_noise=float16"),
                 ("montecarlo", "mc_noise=float16", f"hydra.run.dir={tmp_path / 'mc'}")):
        res = invoke_cli(*args)
        out = res.stderr + res.stdout
        assert res.returncode != 0 and "mc_noise='float16' is invalid" in out, out
        assert "Traceback" not in out
    assert not (tmp_path / "mc").exists()  # refused at validation: no run directory


def test_threads_change_nothing(run):
    """The blocks of a step on 1 or 3 Python threads (one torch thread each): same numbers."""
    critic = Critic.load(run)
    es = critic.system.eval_set("eval10")
    gens = lambda: [derived_generator("mc", 0, "member", s, "thr") for s in critic.seeds]  # noqa: E731
    before = torch.get_num_threads()
    runs = [mc.safety_probabilities(critic.system, critic.members_policy(), es.starts, 5, 40,
                                    generators=gens(), chunk=64, threads=t) for t in (1, 3)]
    assert torch.get_num_threads() == before  # restored
    for (pa, sa), (pb, sb) in zip(*runs, strict=True):
        np.testing.assert_array_equal(pa, pb)
        np.testing.assert_array_equal(sa, sb)


def test_threads_change_nothing_on_reach_avoid():
    """The per-stream noise draws and the reach/leave bookkeeping on threads: same counts."""
    from pirl_cli.systems.reach1d import Reach1D

    system = Reach1D()
    es = system.eval_set(system.eval_names()[0])

    def pol(n_rem, x):  # three policies: the constant controls -1, 0, 1 (one per stream)
        return torch.tensor([-1.0, 0.0, 1.0], dtype=x.dtype)[:, None, None].expand(
            x.shape[0], x.shape[1], 1)

    gens = lambda: [torch.Generator().manual_seed(7 + j) for j in range(3)]  # noqa: E731
    runs = [mc.safety_probabilities(system, pol, es.starts, 8, 50, generators=gens(), chunk=64,
                                    threads=t) for t in (1, 3)]
    for (pa, _), (pb, _) in zip(*runs, strict=True):
        np.testing.assert_array_equal(pa, pb)
    assert len({tuple(p) for p, _ in runs[0]}) == 3  # three different policies


@pytest.mark.parametrize("activation", ["tanh", "softplus"])
def test_fast_forward_scratch_buffers_change_no_number(activation):
    """The fast forward's hidden layers write into per-thread scratch buffers that grow and are
    reused (:class:`pirl_cli.learn.layout.Scratch`): its outputs equal those of a forward with a
    fresh scratch, bit for bit, whatever the calls before (smaller, larger, other widths), an
    output handed out is never overwritten by a later call, and worker threads get their own."""
    from concurrent.futures import ThreadPoolExecutor

    from pirl_cli.learn import layout as layout_mod

    gens = [torch.Generator().manual_seed(k) for k in range(3)]
    nets = [EnsembleMLP(4, [24, 40], 5, activation, gens),
            EnsembleMLP(4, [8], 2, activation, gens)]
    g = torch.Generator().manual_seed(5)
    batches = [torch.randn(3, b, 4, generator=g) for b in (64, 700, 17, 700, 64)]

    def fresh(net, s):
        saved = layout_mod.SCRATCH
        layout_mod.SCRATCH = layout_mod.Scratch()
        try:
            return net(s, None, True).clone()
        finally:
            layout_mod.SCRATCH = saved

    with torch.no_grad():
        want = [[fresh(net, s) for s in batches] for net in nets]
        outs = [(i, j, net(s, None, True)) for j, s in enumerate(batches)
                for i, net in enumerate(nets)]  # interleaved: the buffers grow and shrink
        for i, j, out in outs:  # every output still holds its own numbers
            assert torch.equal(out, want[i][j])

        def on_thread(j):
            return nets[0](batches[j], None, True)

        with ThreadPoolExecutor(2) as pool:
            got = list(pool.map(on_thread, [1, 0, 1, 0, 3, 2]))
        for j, out in zip([1, 0, 1, 0, 3, 2], got, strict=True):
            assert torch.equal(out, want[0][j])


@pytest.mark.parametrize("activation", ["tanh", "softplus"])
def test_cached_inference_layers_follow_theta(activation):
    """The fast forward's inference layers are built once per ``theta`` (:meth:`EnsembleMLP.
    fast_layers`): a subset of members through them gives bit for bit what the forward of
    ``theta[members]`` gives, and an in-place change of ``theta`` (an optimiser step, a
    ``copy_``, an ``add_`` under no_grad) is seen by the next call, never the stale layers."""
    gens = [torch.Generator().manual_seed(k) for k in range(4)]
    imap = InputMap.from_bounds([0.0, -1, -3, 0, 2], [2.0, 1, 3, 0.5, 2.5])
    net = EnsembleMLP(5, [16, 16], 3, activation, gens, input_map=imap)  # folded into layer 0
    g = torch.Generator().manual_seed(9)
    s = torch.randn(4, 100, 5, generator=g)
    sub = torch.tensor([3, 1])
    with torch.no_grad():
        for _ in range(3):
            assert torch.equal(net.forward_members(s, None, True), net.forward_layers(
                net.effective_layers(), s, True))
            assert torch.equal(net.forward_members(s[:2], sub, True),
                               net(s[:2], net.theta[sub].clone(), True))
            assert torch.equal(net.forward_fast_t(s[:2], sub),
                               net(s[:2], net.theta[sub].clone(), True).transpose(1, 2))
            before = net.forward_members(s, None, True).clone()
            net.theta.add_(0.01 * torch.randn(net.theta.shape, generator=g))  # in place
            after = net.forward_members(s, None, True)
            assert not torch.equal(after, before)
            assert torch.equal(after, net.forward_layers(net.effective_layers(), s, True))
