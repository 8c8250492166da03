"""Episode bookkeeping of the augmented problem (docs/design.md §1.1) and the PINN samplers."""

from __future__ import annotations

import math

import pytest
import torch
from conftest import ConstantDrift, make_cfg

from pirl_cli.config import ConfigError, validate_train, whole_steps
from pirl_cli.jobs.train import Trainer
from pirl_cli.learn import problem
from pirl_cli.learn.rng import MemberStreams
from pirl_cli.systems import Beard


def _trainer(system, *overrides):
    cfg = make_cfg("tau_D=1.0", "progress=false", *overrides)
    derived = validate_train(cfg)
    derived["system"] = system
    return Trainer(cfg, derived)


def _run_episodes(tr, n):
    while int(tr.episodes_done.min()) < n:
        tr.step(n)
    return tr.records[0]


def test_steps_are_integers():
    assert whole_steps(1.0, 0.1, "tau") == 10
    assert whole_steps(2.0, 0.1, "tau") == 20
    assert whole_steps(1.5, 0.1, "tau") == 15
    with pytest.raises(ConfigError, match="whole number"):
        whole_steps(1.05, 0.1, "tau")


def test_safe_episode_checks_exactly_eleven_states():
    """tau_D = 1.0: states X_0..X_10 are checked, N + 1 = 11 transitions, reward 1."""
    tr = _trainer(ConstantDrift(c=0.0, x2_0=0.0))
    recs = _run_episodes(tr, 3)
    for ret, safe, length, *_ in recs:
        assert length == 11
        assert ret == 1.0 and safe == 1.0


@pytest.mark.parametrize("exit_step", [1, 5, 10])
def test_exit_at_step_k_ends_with_reward_zero(exit_step):
    """x2_k = x2_0 + k c dt crosses 1 first at k = exit_step (X_10 is checked too)."""
    c = 1.0
    x2_0 = 1.0 - exit_step * c * 0.1 + 0.05  # x2_{k-1} < 1 <= x2_k
    tr = _trainer(ConstantDrift(c=c, x2_0=x2_0))
    recs = _run_episodes(tr, 2)
    for ret, safe, length, *_ in recs:
        assert length == exit_step
        assert ret == 0.0 and safe == 0.0
    # the exit transition is terminal with reward 0: no bootstrap
    last = (int(tr.replay.ptr[0]) - 1) % tr.replay.capacity
    assert bool(tr.replay.done[0, last]) and float(tr.replay.r[0, last]) == 0.0


def test_exit_after_horizon_is_safe():
    """Leaving C only at step 11 (after X_10) does not count: the episode is safe."""
    x2_0 = 1.0 - 11 * 0.1 + 0.05
    tr = _trainer(ConstantDrift(c=1.0, x2_0=x2_0))
    ret, safe, length, *_ = _run_episodes(tr, 1)[0]
    assert (ret, safe, length) == (1.0, 1.0, 11)
    last = (int(tr.replay.ptr[0]) - 1) % tr.replay.capacity
    assert bool(tr.replay.done[0, last]) and float(tr.replay.r[0, last]) == 1.0
    # remaining time in the replay: h = 1.0 at the first transition, 0 at the last
    first = last - 10
    assert math.isclose(float(tr.replay.s[0, first, 0]), 1.0, abs_tol=1e-6)
    assert float(tr.replay.s[0, last, 0]) == 0.0


def test_transition_reward_only_at_last_step():
    system = Beard()
    n = torch.tensor([3, 0, 0])
    x = torch.tensor([[0.0, 0.0], [0.0, 0.0], [0.0, 0.99]])
    u = torch.zeros(3, 1)
    xi = torch.tensor([[0.0, 0.0], [0.0, 0.0], [0.0, 5.0]])
    r, n2, x2, done = problem.transition(system, n, x, u, xi)
    assert r.tolist() == [0.0, 1.0, 1.0]
    assert done.tolist() == [False, True, True]
    assert n2.tolist() == [2, -1, -1]
    # the noise term is in the step: sqrt(dt) sigma xi
    assert torch.allclose(x2[2], x[2] + 0.1 * system.drift(x[2], u[2])
                          + math.sqrt(0.1) * 0.2 * xi[2])


def test_boundary_points_lie_on_their_sets():
    system = Beard()
    u = torch.rand(1, 64, 4, generator=torch.Generator().manual_seed(0))
    s, target = problem.boundary_points(system, 2.0, u)
    term, lat = s[0, :32], s[0, 32:]
    assert torch.all(term[:, 0] == 0)
    assert torch.all(term[:, 1].abs() <= 1.5) and torch.all(term[:, 2].abs() <= 0.9)
    assert torch.all(target[0, :32] == 1.0)  # l_0 = indicator, Omega_P is inside C
    assert torch.all((lat[:, 0] >= 0) & (lat[:, 0] <= 2.0))
    assert torch.all(lat[:, 2].abs() == 1.0)
    assert {float(v) for v in lat[:, 2]} == {-1.0, 1.0}  # both edges are used
    assert torch.all(target[0, 32:] == 0.0)


@pytest.mark.parametrize("lateral, m, n_lateral",
                         [(0.0, 64, 0), (0.25, 64, 16), (1.0, 64, 64), (0.5, 65, 33)])
def test_boundary_lateral_fraction(lateral, m, n_lateral):
    system = Beard()
    u = torch.rand(m, 4, generator=torch.Generator().manual_seed(1))
    s, target = problem.boundary_points(system, 2.0, u, lateral=lateral)
    on_edge = s[:, 2].abs() == 1.0
    assert int(on_edge.sum()) == n_lateral
    assert torch.all(s[~on_edge, 0] == 0) and torch.all(target[~on_edge] == 1.0)
    assert torch.all(target[on_edge] == 0.0)


def test_pde_points_fill_their_box():
    system = Beard()
    u = torch.rand(1, 4000, 3, generator=torch.Generator().manual_seed(0))
    s = problem.pde_points(system, 2.0, u)[0]
    for col, (lo, hi) in zip(range(3), [(0, 2.0), (-1.5, 1.5), (-0.9, 0.9)], strict=True):
        assert s[:, col].min() >= lo and s[:, col].max() <= hi
        assert s[:, col].min() < lo + 0.01 and s[:, col].max() > hi - 0.01


def test_terminal_value_eps():
    system = Beard()
    x = torch.tensor([[0.0, 0.0], [0.0, 0.95], [0.0, 1.0], [0.0, 1.2]])
    assert system.terminal_value(x, 0.0).tolist() == [1.0, 1.0, 0.0, 0.0]
    assert torch.allclose(system.terminal_value(x, 0.1), torch.tensor([1.0, 0.5, 0.0, 0.0]))


def test_seeded_streams_repeat():
    def rows(seed):
        st = MemberStreams([torch.Generator().manual_seed(seed)], row=7, chunk=4)
        return torch.stack([st.next() for _ in range(10)])

    assert torch.equal(rows(3), rows(3))
    assert not torch.equal(rows(3), rows(4))
