"""An ensemble member is a standalone run (issue 4): member k of ``num_seeds=K`` with seed s
follows the run ``num_seeds=1, seed=s+k``; runs are deterministic; the masked optimiser is
torch's Adam per member."""

from __future__ import annotations

import math

import pytest
import torch
from hydra import compose, initialize_config_module

from pirl_cli.config import validate_train
from pirl_cli.optim import MaskedAdam
from pirl_cli.trainer import Trainer

EPISODES = 6
# columns of a record: return, safe, length, epsilon, 4 losses, updates
EXACT = (0, 1, 2, 3, 8)


def _trainer(*overrides: str) -> Trainer:
    with initialize_config_module("pirl_cli.conf", version_base="1.3"):
        cfg = compose("config", overrides=["algorithm.learning_starts=16", *overrides])
    torch.set_num_threads(1)
    return Trainer(cfg, validate_train(cfg))


def _run(episodes: int, *overrides: str) -> Trainer:
    tr = _trainer(*overrides)
    steps = 0
    while int(tr.episodes_done.min()) < episodes:
        tr.step(episodes)
        steps += 1
        assert steps < 200 * episodes
    return tr


def _assert_same_records(a: list[tuple], b: list[tuple], rtol: float = 1e-5) -> None:
    assert len(a) == len(b)
    for e, (ra, rb) in enumerate(zip(a, b, strict=True)):
        for j in EXACT:
            assert ra[j] == rb[j], (e, j, ra, rb)
        for j in range(4, 8):
            if math.isnan(ra[j]):
                assert math.isnan(rb[j]), (e, j)
            else:
                assert math.isclose(ra[j], rb[j], rel_tol=rtol, abs_tol=1e-9), (e, j, ra, rb)


@pytest.mark.parametrize("algo", ["pirl", "dqn", "pirl_all_double"])
def test_member_equals_standalone_run(algo):
    if algo == "pirl_all_double":  # the boundary condition on every action, double-DQN target
        algo = "pirl algorithm.boundary_actions=all algorithm.double_q=true"
    ens = _run(EPISODES, *f"algorithm={algo}".split(), "num_seeds=3", "seed=5")
    assert [len(r) for r in ens.records] == [EPISODES] * 3
    assert int(ens.updates.sum()) > 0
    for k in (0, 2):
        solo = _run(EPISODES, *f"algorithm={algo}".split(), "num_seeds=1", f"seed={5 + k}")
        _assert_same_records(ens.records[k], solo.records[0])
        # same weights at the end, to float tolerance (members that finished early froze)
        assert torch.allclose(ens.theta[k], solo.theta[0], rtol=1e-4, atol=1e-6)
    # the members are different runs
    assert ens.records[0] != ens.records[1]


def test_same_seed_same_records():
    a = _run(EPISODES, "num_seeds=2", "seed=3")
    b = _run(EPISODES, "num_seeds=2", "seed=3")
    assert a.records == b.records
    assert torch.equal(a.theta, b.theta)
    c = _run(EPISODES, "num_seeds=2", "seed=4")
    assert c.records != a.records


def test_members_statistically_like_standalone_starts():
    """Reset states of the members are U(Omega_D) draws, independent across members: the
    first start state of 64 members has the uniform's mean and variance (loose 5-sigma bounds)
    and no two members start alike."""
    tr = _trainer("num_seeds=64", "seed=11")
    tr.step(1)
    x0 = tr.replay.s[:, 0, 1:].double()  # [K, n] first stored state of each member
    lo = tr.system.omega_D.lo
    hi = tr.system.omega_D.hi
    mean, var = (lo + hi) / 2, (hi - lo) ** 2 / 12
    n = x0.shape[0]
    assert torch.all((x0.mean(0) - mean).abs() < 5 * torch.sqrt(var / n))
    assert torch.all((x0.var(0) / var - 1).abs() < 5 * math.sqrt(2 / (n - 1)) + 0.2)
    assert torch.unique(x0[:, 0]).numel() == n


@pytest.mark.parametrize("fused", [True, False])
def test_masked_adam_is_torch_adam_per_member(fused, monkeypatch):
    import pirl_cli.optim as optim

    if fused and not optim._FUSED:
        pytest.skip("torch has no fused CPU Adam")
    monkeypatch.setattr(optim, "_FUSED", fused)
    K, P = 3, 40
    g = torch.Generator().manual_seed(0)
    theta0 = torch.randn(K, P, generator=g)
    theta = theta0.clone()
    opt = MaskedAdam(theta, lr=1e-2)
    params = [torch.nn.Parameter(theta0[k].clone()) for k in range(K)]
    refs = [torch.optim.Adam([p], lr=1e-2, fused=True) for p in params]
    for _ in range(30):
        grad = torch.randn(K, P, generator=g)
        mask = torch.rand(K, generator=g) < 0.7
        opt.step(grad, mask)
        for k in range(K):
            if mask[k]:
                params[k].grad = grad[k].clone()
                refs[k].step()
    ref = torch.stack([p.detach() for p in params])
    if fused:
        assert torch.equal(theta, ref)
    else:
        assert torch.allclose(theta, ref, rtol=1e-5, atol=1e-6)
    assert opt.t.tolist() == [float(r.state[p]["step"]) for r, p in zip(refs, params,
                                                                       strict=True)]
