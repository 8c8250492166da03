"""An ensemble member is a standalone run (issue 4, made exact by issue 11): member k of
``num_seeds=K`` with seed s follows the run ``num_seeds=1, seed=s+k`` bit for bit; runs are
deterministic; the masked optimiser is torch's Adam per member."""

from __future__ import annotations

import math

import pytest
import torch
from hydra import compose, initialize_config_module

from pirl_cli.jobs.train import build_trainer
from pirl_cli.learn.dqn import DQNTrainer as Trainer
from pirl_cli.learn.optim import MaskedAdam

EPISODES = 40
# past learning_starts, the epsilon schedule (eps_min after ~150 steps) and part of the cosine
# learning-rate schedule
SCHEDULES = ("algorithm.learning_starts=16", "algorithm.eps_decay=2e-2",
             "algorithm.eps_min=0.05", "algorithm.lr_final=1e-5",
             "algorithm.lr_decay_episodes=30", "tau_D=1.0")


def _trainer(*overrides: str) -> Trainer:
    with initialize_config_module("pirl_cli.conf", version_base="1.3"):
        cfg = compose("config", overrides=[*SCHEDULES, *overrides])
    torch.set_num_threads(1)
    return build_trainer(cfg)


def _run(episodes: int, *overrides: str) -> Trainer:
    tr = _trainer(*overrides)
    steps = 0
    while int(tr.episodes_done.min()) < episodes:
        tr.step(episodes)
        steps += 1
        assert steps < 200 * episodes
    return tr


def _same_records(a: list[tuple], b: list[tuple]) -> bool:
    """Equal records, NaN (an episode without updates) equal to NaN."""
    return len(a) == len(b) and all(
        len(ra) == len(rb) and all(x == y or (math.isnan(x) and math.isnan(y))
                                   for x, y in zip(ra, rb, strict=True))
        for ra, rb in zip(a, b, strict=True))


@pytest.mark.parametrize("algo", ["pirl", "dqn", "pirl_paper", "pirl_double"])
def test_member_equals_standalone_run_bit_for_bit(algo):
    extra = ["algorithm=pirl", "algorithm.double_q=true"] if algo == "pirl_double" else \
        [f"algorithm={algo}"]
    ens = _run(EPISODES, *extra, "num_seeds=3", "seed=5")
    assert [len(r) for r in ens.records] == [EPISODES] * 3
    assert int(ens.updates.min()) > 0 and float(ens.epsilon.max()) == 0.05
    for k in (0, 2):
        solo = _run(EPISODES, *extra, "num_seeds=1", f"seed={5 + k}")
        assert _same_records(ens.records[k], solo.records[0])
        assert torch.equal(ens.theta[k], solo.theta[0])
        assert torch.equal(ens.theta_hat[k], solo.theta_hat[0])
        assert torch.equal(ens.opt.m[k], solo.opt.m[0])
        assert torch.equal(ens.opt.v[k], solo.opt.v[0])
        assert ens.opt.t[k] == solo.opt.t[0]
    # the members are different runs
    assert not _same_records(ens.records[0], ens.records[1])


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
    import pirl_cli.learn.optim as optim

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
