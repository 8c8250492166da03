"""The regret decomposition against things that cannot be wrong: zero for the DP's own greedy
policy, and summing to ``Psi* - Psi^pi`` (by an independent Monte Carlo) for a fixed policy."""

import numpy as np
import pytest
import torch

from pirl_cli.systems.beard import Beard
from pirl_cli.truth import dp
from pirl_cli.truth.montecarlo import constant_policy, safety_probability
from pirl_cli.truth.regret import regret_decomposition

N = 6


@pytest.fixture(scope="module")
def setup():
    system = Beard()
    sol = dp.solve(system, N)
    g = torch.Generator().manual_seed(0)
    starts = torch.stack([torch.rand(40, generator=g) * 3 - 1.5,
                          torch.rand(40, generator=g) * 2 - 1], dim=-1).double()
    return system, sol, starts


def test_dp_greedy_policy_has_no_regret(setup):
    system, sol, starts = setup
    per_step, per_start, _ = regret_decomposition(
        system, sol.policy(), sol, starts, 20, generator=torch.Generator().manual_seed(1))
    assert per_step.shape == (N,) and per_start.shape == (starts.shape[0],)
    assert np.all(per_step >= 0) and per_step.sum() < 1e-9


@pytest.mark.parametrize("u", [0.0, 1.0])
def test_regret_sums_to_the_gap(setup, u):
    system, sol, starts = setup
    pol = constant_policy(system, u)
    per_step, per_start, se = regret_decomposition(
        system, pol, sol, starts, 2000, generator=torch.Generator().manual_seed(2))
    p, p_se = safety_probability(system, pol, starts, N, 20000, dtype=torch.float64,
                                 generator=torch.Generator().manual_seed(3))
    gap = float(sol.value(N, starts).mean()) - float(p.mean())
    se_gap = float(np.sqrt((p_se**2).sum()) / len(p))
    assert gap > 0.01  # a constant control is clearly suboptimal here: the test has teeth
    assert abs(per_step.sum() - gap) < 4 * np.hypot(se, se_gap) + 2e-4  # 2e-4: DP interpolation
    assert np.isclose(per_start.mean(), per_step.sum())


def test_a_control_outside_the_action_set_is_assessed_at_that_control(setup):
    """(It was refused before issue 19: a TD3 actor's or a control grid's controls.) The regret
    is ``max_a Q* - Q*(x, u)`` at the control taken, so the sum is still the gap."""
    system, sol, starts = setup
    pol = constant_policy(system, 0.3)
    per_step, _, se = regret_decomposition(system, pol, sol, starts, 2000,
                                           generator=torch.Generator().manual_seed(2))
    p, p_se = safety_probability(system, pol, starts, N, 20000, dtype=torch.float64,
                                 generator=torch.Generator().manual_seed(3))
    gap = float(sol.value(N, starts).mean()) - float(p.mean())
    se_gap = float(np.sqrt((p_se**2).sum()) / len(p))
    assert gap > 0.01
    assert abs(per_step.sum() - gap) < 4 * np.hypot(se, se_gap) + 2e-4


def test_regret_of_a_state_dependent_suboptimal_policy_is_its_gap(setup):
    """A policy that is the DP's greedy one except in the upper half-plane (x2 > 0.3) with more
    than 3 steps to go, where it takes the opposite action: its regret is concentrated where it
    errs, and its sum equals the Monte Carlo gap within the standard errors."""
    system, sol, starts = setup
    greedy = sol.policy()
    acts = system.actions

    def pol(n, x):
        u = greedy(n, x)
        wrong = (x[:, 1] > 0.3) & (n > 3)
        return torch.where(wrong[:, None], -u, u).to(acts.dtype)

    per_step, per_start, se = regret_decomposition(
        system, pol, sol, starts, 400, generator=torch.Generator().manual_seed(4))
    p, p_se = safety_probability(system, pol, starts, N, 4000, dtype=torch.float64,
                                 generator=torch.Generator().manual_seed(5))
    gap = float(sol.value(N, starts).mean()) - float(p.mean())
    se_gap = float(np.sqrt((p_se**2).sum()) / len(p))
    assert gap > 10 * np.hypot(se, se_gap)  # the test has teeth
    assert per_step[N - 3:].sum() < 1e-9  # with 3 or fewer steps to go it is the DP's policy
    assert abs(per_step.sum() - gap) < 4 * np.hypot(se, se_gap) + 2e-4  # 2e-4: DP interpolation
