"""The defects of the review of issue 19 (item 4), each pinned by a test that failed before its
fix: the regret decomposition against a DP over other controls than the policy's (a control
grid, a TD3 actor), reward shaping on systems other than beard, the Monte Carlo stream of
``pirl montecarlo grid=null``, and the precision of evaluation Monte Carlo."""

from __future__ import annotations

import json

import h5py
import numpy as np
import pytest
import torch
from conftest import make_cfg, run_cli

from pirl_cli.config import ConfigError, validate_train
from pirl_cli.jobs.evaluate import evaluate_checkpoint
from pirl_cli.jobs.train import train
from pirl_cli.learn import problem
from pirl_cli.systems.base import System
from pirl_cli.systems.beard import Beard
from pirl_cli.systems.interval import Interval
from pirl_cli.truth import dp
from pirl_cli.truth.montecarlo import constant_policy, safety_probability
from pirl_cli.truth.regret import q_at, regret_decomposition

N = 6


def _starts(n: int, dim: int, seed: int = 0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    if dim == 1:
        return (torch.rand(n, 1, generator=g, dtype=torch.float64) * 1.8 - 0.9)
    return torch.stack([torch.rand(n, generator=g) * 3 - 1.5,
                        torch.rand(n, generator=g) * 2 - 1], dim=-1).double()


def _regret_and_gap(system, pol, sol, starts, paths=1000, mc_paths=10000):
    """``(regret sum, MC gap, tolerance)``: the decomposition and an independent Monte Carlo."""
    per_step, _, se = regret_decomposition(system, pol, sol, starts, paths,
                                           generator=torch.Generator().manual_seed(2))
    p, p_se = safety_probability(system, pol, starts, sol.n_steps, mc_paths,
                                 dtype=torch.float64, generator=torch.Generator().manual_seed(3))
    gap = float(sol.value(sol.n_steps, starts).mean()) - float(p.mean())
    se_gap = float(np.sqrt((p_se**2).sum()) / len(p))
    return float(per_step.sum()), gap, 4 * np.hypot(se, se_gap) + 2e-4  # 2e-4: DP interpolation


# --- 1. regret: controls matched by value, Q* at a continuous control ------------------------
@pytest.fixture(scope="module")
def interval_grid9():
    """interval's DP over 9 control levels ([-1, -0.75, ..., 1]): interval's 5 actions are in
    the grid, at other indices (0.5 is action 3 of the system, control 6 of the grid)."""
    system = Interval()
    return system, dp.solve(dp.with_control_grid(system, 9), N), _starts(40, 1)


def test_regret_against_a_control_grid_reads_the_policy_s_control_by_value(interval_grid9):
    system, sol, starts = interval_grid9
    pol = constant_policy(system, 0.5)  # one of the system's actions and of the grid's controls
    reg, gap, tol = _regret_and_gap(system, pol, sol, starts)
    assert gap > 0.01  # a constant control is clearly suboptimal: the test has teeth
    assert abs(reg - gap) < tol, (reg, gap, tol)


def test_regret_at_a_continuous_control_sums_to_the_gap(interval_grid9):
    """A proportional controller and a constant 0.3 take controls the DP never maximised over:
    their regret is Q* at their own controls."""
    system, sol, starts = interval_grid9

    def proportional(n, x):  # towards the centre (never one of the grid's controls but 0)
        return (-0.7 * x).clamp(-1.0, 1.0)

    for pol in (proportional, constant_policy(system, 0.3)):
        reg, gap, tol = _regret_and_gap(system, pol, sol, starts)
        assert gap > 0.01
        assert abs(reg - gap) < tol, (reg, gap, tol)


def test_q_at_equals_the_dp_q_values_at_the_dp_controls():
    """``q_at`` is the DP's own expectation: bit for bit the cached smoothing on beard (one
    noise level), and the closed-form sum of ``q_values(exact=True)`` on interval with
    control-dependent noise (one noise level per control)."""
    x2 = _starts(30, 2) * torch.tensor([1.0, 0.9], dtype=torch.float64)
    beard = Beard()
    sol = dp.solve(beard, 3, resolution=[121, 81])
    q = sol.q_values(2, x2)
    for a in range(beard.num_actions):
        assert torch.equal(q_at(sol, 2, x2, beard.actions[a].expand(30, -1)), q[:, a])
    noisy = Interval(control_noise=0.5)
    sol = dp.solve(noisy, 3)
    x1 = _starts(30, 1)
    qe = sol.q_values(2, x1, exact=True)
    for a in range(noisy.num_actions):
        got = q_at(sol, 2, x1, noisy.actions[a].expand(30, -1))
        assert torch.allclose(got, qe[:, a], rtol=0, atol=1e-12)


def test_regret_with_control_dependent_noise_at_a_continuous_control():
    system = Interval(control_noise=0.5)
    sol = dp.solve(system, N)
    starts = _starts(30, 1)

    def pol(n, x):  # towards the centre, proportionally (never one of the actions but 0)
        return (-0.7 * x).clamp(-1.0, 1.0)

    reg, gap, tol = _regret_and_gap(system, pol, sol, starts)
    assert gap > 0.01
    assert abs(reg - gap) < tol, (reg, gap, tol)


INTERVAL_RUN = ("system=interval", "tau=0.5", "tau_D=0.5", "progress=false", "dtype=float64")


def _check_regret(res: dict) -> None:
    assert len(res["regret_by_step"]) == res["n_steps"]
    tol = 4 * np.hypot(res["regret_sum_se"], res["policy_mc_mean_grid99_se"]) + 2e-3
    assert abs(res["regret_sum"] - res["optimality_gap_grid99"]) < tol, res


def test_evaluate_regret_of_a_td3_checkpoint(tmp_path):
    """It aborted ("the policy took an action outside system.actions") and wrote nothing."""
    train(make_cfg(*INTERVAL_RUN, "episodes=6", "seed=5", "algorithm=td3_pirl"),
          tmp_path / "td3")
    ck = tmp_path / "td3" / "checkpoint.h5"
    res = evaluate_checkpoint(ck, paths=50, paths_policy=200, regret_paths=50)
    assert res["control_levels"] == 11
    _check_regret(res)
    with h5py.File(ck.with_name("evaluation.h5")) as f:
        assert f["regret_by_step"].shape == (1, res["n_steps"])
        assert np.isclose(f["summary/regret_sum"][0], res["regret_sum"])


def test_evaluate_regret_of_a_dqn_checkpoint_on_a_control_grid(tmp_path):
    """interval's actions [-1, -0.5, 0, 0.5, 1] are controls 0, 2, 4, 6, 8 of the 9-level grid:
    read at their indices 0..4 of the grid they were the wrong controls (this run's greedy
    actions -1 and -0.5: regret 0.196 against the Monte Carlo gap 0.166, tolerance 0.009)."""
    train(make_cfg(*INTERVAL_RUN, "episodes=30", "seed=1", "algorithm=dqn"), tmp_path / "dqn")
    res = evaluate_checkpoint(tmp_path / "dqn" / "checkpoint.h5", paths=50, paths_policy=1000,
                              regret_paths=400, control_levels=9)
    _check_regret(res)


# --- 2. reward shaping on the system's signed distance ----------------------------------------
def _paper_shaped(reward, x, done, c):
    """The formula of problem.shaped_reward before issue 19 (the paper's, on x2)."""
    return reward + c * (1.0 - x[..., 1] ** 2) * (~done).to(x.dtype)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_reward_shaping_on_beard_is_the_paper_s_bit_for_bit(dtype):
    g = torch.Generator().manual_seed(0)
    x = (torch.rand(4096, 2, generator=g, dtype=torch.float64) * 2 - 1).to(dtype)
    reward = (torch.rand(4096, generator=g) < 0.1).to(dtype)
    done = torch.rand(4096, generator=g) < 0.3
    beard = Beard()
    got = problem.shaped_reward(reward, x, done, 0.05, beard)
    assert torch.equal(got, _paper_shaped(reward, x, done, 0.05))
    # the signed-distance default reduces to it (exact arithmetic): s = 1 - |x2|, s (2 - s)
    assert beard.shaping_scale == 1.0
    x64 = x.double()
    assert torch.allclose(System.shaping(beard, x64), 1.0 - x64[:, 1] ** 2, rtol=0, atol=1e-15)


def test_reward_shaping_on_interval_shapes_on_its_coordinate():
    """It indexed x[..., 1] on a 1-D state (IndexError)."""
    x = torch.linspace(-1.9, 1.9, 39, dtype=torch.float64)[:, None]
    done = torch.zeros(39, dtype=torch.bool)
    for L in (1.0, 2.0):
        got = problem.shaped_reward(torch.zeros(39, dtype=torch.float64), x, done, 0.05,
                                    Interval(L=L))
        expect = 0.05 * (1.0 - (x[:, 0] / L) ** 2).clamp(min=0.0)  # the paper's, scaled to C
        assert torch.allclose(got, expect, rtol=0, atol=1e-15)
    done[::2] = True  # terminal transitions are not shaped
    got = problem.shaped_reward(torch.ones(39, dtype=torch.float64), x, done, 0.05, Interval())
    assert torch.equal(got[::2], torch.ones(20, dtype=torch.float64))


def test_reward_shaping_refuses_reach_avoid_in_one_line(tmp_path):
    with pytest.raises(ConfigError, match="reach_avoid problem: reward shaping") as exc:
        validate_train(make_cfg("system=reach1d", "algorithm=reward_shaping"))
    assert "\n" not in str(exc.value)
    validate_train(make_cfg("system=interval", "algorithm=reward_shaping"))  # accepted
    p = run_cli("train", "system=reach1d", "algorithm=reward_shaping", "episodes=2",
                f"hydra.run.dir={tmp_path}")
    assert p.returncode == 2 and len(p.stderr.strip().splitlines()) == 1, p.stderr
    assert "reward shaping" in p.stderr


def test_reward_shaping_trains_on_interval(tmp_path):
    train(make_cfg("system=interval", "algorithm=reward_shaping", "tau=0.5", "tau_D=0.5",
                   "episodes=3", "progress=false"), tmp_path / "rs")
    assert (tmp_path / "rs" / "checkpoint.h5").exists()


# --- 3. pirl montecarlo policy=checkpoint grid=null: the stream of the resolved set ------------
@pytest.fixture(scope="module")
def interval_ckpt(tmp_path_factory):
    run = tmp_path_factory.mktemp("mc") / "run"
    train(make_cfg(*INTERVAL_RUN, "episodes=8", "seed=2", "num_seeds=2"), run)
    return run / "checkpoint.h5"


@pytest.mark.parametrize("grid", [None, "grid99"])
def test_montecarlo_of_a_checkpoint_equals_evaluate_on_the_same_set(tmp_path, interval_ckpt,
                                                                    grid):
    """grid=null keyed its streams on the string "None": other numbers than evaluate's."""
    ev = evaluate_checkpoint(interval_ckpt, paths=10, paths_policy=40, exact=False)
    args = ["montecarlo", "policy=checkpoint", f"checkpoint={interval_ckpt}", "paths=40",
            "tau=0.5", "plot=false", f"hydra.run.dir={tmp_path}", "--json"]
    if grid is not None:
        args.append(f"grid={grid}")
    p = run_cli(*args)
    assert p.returncode == 0, p.stderr
    doc = json.loads(p.stdout)
    assert doc["set"]["name"] == "grid99"
    got = [m["mean"] for m in doc["members"]]
    want = [m["policy_mc_mean_grid99"] for m in ev["members"]]
    assert got == want, (got, want)
    with h5py.File(tmp_path / "montecarlo.h5") as f, \
            h5py.File(interval_ckpt.with_name("evaluation.h5")) as g:
        assert f["probability"].shape == (2, 99)
        assert np.array_equal(np.asarray(f["probability"]).mean(1),
                              np.asarray(g["summary/policy_mc_mean_grid99"]))


# --- 4. evaluation Monte Carlo in float64 -------------------------------------------------------
def test_evaluate_runs_its_monte_carlo_in_float64(interval_ckpt):
    """It ran in float32 (safety_probability's former default) while the docs said float64.
    The states are float64 (the default dtype); the noise is drawn in float32 (``mc_noise``,
    issue 22), and drawn in float64 it is another stream."""
    import inspect

    from pirl_cli.jobs.critic import Critic
    from pirl_cli.learn.rng import derived_generator

    assert inspect.signature(safety_probability).parameters["dtype"].default == torch.float64
    ev = evaluate_checkpoint(interval_ckpt, paths=30, paths_policy=5, exact=False)
    critic = Critic.load(interval_ckpt)
    cs = critic.system.eval_set("grid19")
    n = ev["n_steps"]
    m = ev["members"][1]
    for noise, same in (("float32", True), ("float64", False)):
        p, _ = safety_probability(critic.system, critic.policy(1), cs.starts, n, 30,
                                  dtype=torch.float64, noise=noise, generator=derived_generator(
                                      "mc", 0, "member", critic.seeds[1], "grid19"))
        assert np.array_equal(np.asarray(m["policy_mc_grid"]["values"]), p) == same, noise
