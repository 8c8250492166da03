"""`pirl solve control_levels=L`: the DP over a grid of the control box (issue 13, "Ground truth
for continuous controls").

On ``interval`` (tau = 2, dt = 0.1, 20 steps): with ``control_noise = 0`` the optimum is
bang-bang and the fine grid adds next to nothing; with ``control_noise = 0.5`` it is interior,
the fine grid beats the 5 actions by ~3.6e-3 in the mean (10x the DP's grid error) and the
refinement ``L -> 2 L - 1`` moves the values by O(1/(L-1)^2).
"""

from __future__ import annotations

import json
from pathlib import Path

import h5py
import numpy as np
import pytest
import torch
from conftest import run_cli
from omegaconf import OmegaConf
from typer.testing import CliRunner

from pirl_cli.cli import app
from pirl_cli.config import ConfigError
from pirl_cli.jobs.solve import cross_check, validate_solve
from pirl_cli.systems.base import System
from pirl_cli.systems.build import build_system
from pirl_cli.truth import dp

CONF = Path(__file__).resolve().parent.parent / "conf" / "system"
N = 20  # tau = 2 at dt = 0.1
FIVE = [-1.0, -0.5, 0.0, 0.5, 1.0]


def _system(name: str = "interval", **overrides):
    cfg = OmegaConf.load(CONF / f"{name}.yaml")
    for k, v in overrides.items():
        cfg[k] = v
    return build_system(cfg)


def _refinement_tol(levels: int) -> float:
    """Bound on the change of V_N when L levels become 2 L - 1 (measured: 6.5e-4, 1.6e-4 and
    3.8e-5 at L = 11, 21, 41: second order in the control spacing)."""
    return 0.1 / (levels - 1) ** 2


class Push2(System):
    """``dX = u dt + 0.3 dW`` in the plane with a 2-D control in ``[-1, 1] x [0, 2]``
    (explicit actions: the box is their range), safe set ``|x_i| < 1``."""

    state_dim = 2
    noise_dim = 2
    control_dim = 2

    def __init__(self):
        box = [[-1.0, 1.0], [-1.0, 1.0]]
        super().__init__("push2", 0.1, [[-1.0, 0.0], [1.0, 2.0], [0.0, 1.0]], box, box, None,
                         evaluation={"sets": {"g9": {"grid": [[-0.9, 0.9, 9], [-0.9, 0.9, 9]]}}})

    def drift(self, x, u):
        return u.to(x) + torch.zeros_like(x)

    @property
    def sigma_diag(self):
        return torch.full((2,), 0.3, dtype=torch.float64)

    def signed_distance(self, x):
        return (1.0 - x.abs()).min(-1).values


@pytest.fixture(scope="module", autouse=True)
def one_thread():
    """These 1-D problems are small: torch's intra-op threads only add overhead (and much of
    it on a loaded machine)."""
    old = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(old)


@pytest.fixture(scope="module")
def noisy():
    """interval with control_noise = 0.5: the 5 actions and control grids of 11, 21, 41."""
    s = _system(control_noise=0.5)
    return s, {L: dp.solve(dp.with_control_grid(s, L), N) for L in (None, 11, 21, 41)}


# ------------------------------------------------------------------------------------------
# the grid and the wrapped system
# ------------------------------------------------------------------------------------------
def test_control_grid_values_and_wrapper():
    s = _system()
    for L in (2, 11, 21, 41):
        v = dp.control_grid(s, L)[:, 0]
        assert torch.allclose(v, torch.linspace(-1.0, 1.0, L, dtype=torch.float64), atol=1e-15)
        assert torch.equal(v, -v.flip(0))  # exactly symmetric, an exact 0 for odd L
        assert torch.equal(dp.control_grid(s, 2 * L - 1)[::2, 0], v)  # 2L-1 nests L
    w = dp.with_control_grid(s, 21)
    assert isinstance(w, type(s)) and w.num_actions == 21 and s.num_actions == 5
    assert all(float(a) in w.actions[:, 0].tolist() for a in FIVE)
    d = w.describe()
    assert d["control_grid"] == {"levels": 21, "box": [[-1.0, 1.0]], "count": 21}
    assert "control_grid" not in s.describe() and s.actions[:, 0].tolist() == FIVE
    assert dp.with_control_grid(w, 11).describe() == dp.with_control_grid(s, 11).describe()
    assert dp.with_control_grid(s, None) is s
    # everything else is the system's own
    x = torch.tensor([[0.3]], dtype=torch.float64)
    assert torch.equal(w.nominal(x), s.nominal(x)) and w.has_closed_form
    # the cache key tells the grids apart
    keys = {dp.settings_key(dp.resolve(dp.with_control_grid(s, L), N)) for L in (None, 5, 21)}
    assert len(keys) == 3
    # two inputs: the cartesian product, the box from the actions' range
    p = dp.with_control_grid(Push2(), 3)
    assert p.actions.tolist() == [[a, b] for a in (-1.0, 0.0, 1.0) for b in (0.0, 1.0, 2.0)]
    assert p.describe()["control_grid"]["box"] == [[-1.0, 1.0], [0.0, 2.0]]


@pytest.mark.parametrize("levels", [5, 11, 21])
def test_action_levels_grid_is_the_dp_control_grid(levels):
    """A system's default action grid (``actions: null``, ``action_levels = L``: planar) is the
    DP's grid over ``L`` levels bit for bit (float64), so a DQN trained on 11 levels acts on
    exactly the DP reference's controls (issue 23 item 2; a float32 ``linspace`` put 11
    levels 1e-8 off it); the shipped 5-level grids are the values they always were."""
    cfg = OmegaConf.load(CONF / "planar.yaml")
    cfg.action_levels = levels
    s = build_system(cfg)
    assert s.actions.dtype == torch.float64 and s.num_actions == levels ** 2
    assert torch.equal(s.actions, dp.control_grid(s, levels))
    assert 0.0 in s.actions[:, 0].tolist() or levels % 2 == 0
    if levels == 5:
        old = torch.linspace(-1.0, 1.0, 5)  # the float32 grid before: exact for 5 levels
        assert torch.equal(s.actions, torch.cartesian_prod(old, old).double())
    else:
        assert s.actions[1, 1].item() == -1.0 + 2.0 / (levels - 1)  # -0.8: not float32's


@pytest.mark.parametrize("levels", [1, -3, 0, "x", 2.5, True])
def test_bad_levels(levels):
    cfg = OmegaConf.create({"system": OmegaConf.load(CONF / "interval.yaml"),
                            "integrator": "euler", "tau": 2.0, "control_levels": levels})
    with pytest.raises(ConfigError, match="control_levels") as exc:
        validate_solve(cfg)
    assert "\n" not in str(exc.value)


def test_too_many_controls_refused():
    with pytest.raises(ValueError, match="at most 4096"):
        dp.with_control_grid(Push2(), 65)  # 4225 controls


@pytest.mark.parametrize("name,count", [("interval", 9), ("reach1d", 9), ("pendulum", 9),
                                        ("dubins", 9), ("dubins_reach", 9), ("beard", 9)])
def test_every_shipped_system(name, count):
    """validate_solve wraps every shipped system (whatever its constructor takes); the box is
    the system's own (given or the actions' range), so the 9-level grid nests its actions."""
    base = _system(name)
    cfg = OmegaConf.create({"system": OmegaConf.load(CONF / f"{name}.yaml"),
                            "integrator": "euler", "tau": 1.0, "control_levels": 9})
    s = validate_solve(cfg)
    assert s.num_actions == count and s.describe()["control_grid"]["levels"] == 9
    assert torch.equal(s.control_box, base.control_box)
    assert all(a in s.actions[:, 0].tolist() for a in base.actions[:, 0].tolist())


def test_cartpole_still_refused():
    cfg = OmegaConf.create({"system": OmegaConf.load(CONF / "cartpole.yaml"),
                            "integrator": "euler", "tau": 1.0, "control_levels": 9})
    with pytest.raises(ConfigError, match="pirl montecarlo"):
        validate_solve(cfg)


def test_nested_grid_never_loses_beard():
    """More controls (a superset) never lower V at the grid nodes (the DP is monotone)."""
    s = _system("beard")
    kw = dict(resolution=[61, 41])
    a = dp.solve(s, 5, **kw)
    b = dp.solve(dp.with_control_grid(s, 9), 5, **kw)
    assert (b.V[-1] >= a.V[-1] - 1e-12).all()
    assert float((b.V[-1] - a.V[-1]).max()) < 0.02


# ------------------------------------------------------------------------------------------
# interval: bang-bang without control noise, interior with it
# ------------------------------------------------------------------------------------------
def test_bang_bang_fine_grid_equals_five_actions():
    s = _system()  # control_noise = 0
    es = s.eval_set("grid99")
    a = dp.solve(s, N)
    b = dp.solve(dp.with_control_grid(s, 21), N)
    assert a.settings["scheme"] == b.settings["scheme"] == "exact"
    d = (b.value(N, es.starts) - a.value(N, es.starts)).numpy()
    # nested (21 levels contain the 5): never below; above only by the chain's own non-bang-bang
    # steps near x = 0 (1.6e-4 in the mean, 3e-4 at most: of the order of the grid error)
    assert d.min() >= -1e-12 and d.max() < 1e-3 and d.mean() < 5e-4
    x = torch.tensor([[-0.9], [-0.5], [-0.2], [0.2], [0.5], [0.9]], dtype=torch.float64)
    u = b.policy()(torch.full((6,), N), x)[:, 0]
    assert u.tolist() == [1.0, 1.0, 1.0, -1.0, -1.0, -1.0]  # bang-bang towards the centre


def test_control_noise_fine_grid_beats_five_actions(noisy):
    s, sols = noisy
    es = s.eval_set("grid99")
    v5 = sols[None].value(N, es.starts).numpy()
    v21 = sols[21].value(N, es.starts).numpy()
    assert sols[21].settings["scheme"] == "exact" and "action_noise" in sols[21].settings
    # the DP's own error here: half the spacing moves the values by ~3.5e-4 at most
    grid_err = dp.convergence_report(dp.with_control_grid(s, 21), N, base=sols[21],
                                     variants=("half_spacing",))["half_spacing"]
    gain = v21 - v5
    assert gain.mean() > 2.5e-3 and gain.min() > 1e-3  # measured 3.6e-3 and 1.9e-3
    assert gain.mean() > 5 * grid_err["max_abs_change"]
    # the optimum is interior: a control that is none of the 5 actions, |u| < 1
    x = torch.tensor([[0.35], [-0.35]], dtype=torch.float64)
    u = sols[21].policy()(torch.full((2,), N), x)[:, 0].tolist()
    assert all(abs(v) < 1 and min(abs(v - a) for a in FIVE) > 0.05 for v in u), u
    assert u[0] == -u[1] < 0  # towards the centre, symmetric
    # the means increase with the grid (nested: 11 -> 21 -> 41 is not nested from 5, but close)
    means = [sols[L].mean_on(es) for L in (None, 11, 21, 41)]
    assert means == sorted(means)


@pytest.mark.parametrize("levels", [11, 21])
def test_refinement_change_shrinks_with_levels(noisy, levels):
    s, sols = noisy
    rep = dp.convergence_report(dp.with_control_grid(s, levels), N, base=sols[levels],
                                variants=("fine_controls",))
    fc = rep["fine_controls"]
    assert fc["control_levels"] == 2 * levels - 1 and fc["controls"] == 2 * levels - 1
    assert set(rep) >= {"base", "settings", "sets", "fine_controls"}
    assert 0 < fc["max_abs_change"] < _refinement_tol(levels)
    for name in rep["sets"]:
        assert 0 <= fc[name]["mean_change"] < _refinement_tol(levels)  # nested: never lower


def test_greedy_policy_monte_carlo_matches_v(noisy):
    s, sols = noisy
    w = dp.with_control_grid(s, 21)
    checks = cross_check(w, sols[21], N, 4000, "euler", seed=3)
    assert len(checks) == 6 and max(abs(c["z"]) for c in checks) < 4, checks
    # the policy's controls are grid values
    x = torch.linspace(-0.9, 0.9, 37, dtype=torch.float64)[:, None]
    u = sols[21].policy()(torch.full((37,), N), x)[:, 0]
    grid = w.actions[:, 0]
    assert all(bool((grid == v).any()) for v in u)


def test_solution_file_records_the_grid(tmp_path, noisy):
    s, sols = noisy
    w = dp.with_control_grid(s, 21)
    path = dp.save_solution(tmp_path / "solution.h5", sols[21])
    with h5py.File(path) as f:
        assert np.array_equal(f["actions"][...], w.actions.numpy())
        st = json.loads(f.attrs["settings"])
        assert st["system"]["control_grid"]["levels"] == 21
        assert int(f["greedy"][...].max()) < 21
    sol = dp.load_solution(path, w)
    x = torch.tensor([[0.35]], dtype=torch.float64)
    assert torch.equal(sol.policy()(torch.tensor([N]), x), sols[21].policy()(torch.tensor([N]), x))
    with pytest.raises(ValueError, match="computed for system"):
        dp.load_solution(path, s)  # the 5-action system is another one


# ------------------------------------------------------------------------------------------
# the command line
# ------------------------------------------------------------------------------------------
def test_cli_solve_control_levels_json(tmp_path):
    p = run_cli("solve", "system=interval", "system.control_noise=0.5", "control_levels=21",
                "convergence=true", "mc_paths=1000", "cache=false", "threads=1",
                f"hydra.run.dir={tmp_path}",
                "--json")
    assert p.returncode == 0, p.stderr
    doc = json.loads(p.stdout)
    assert doc["control_levels"] == 21 and doc["controls"]["count"] == 21
    assert doc["controls"]["values"][0][10] == 0.0 and doc["controls"]["box"] == [[-1.0, 1.0]]
    assert doc["settings"]["system"]["control_grid"]["levels"] == 21
    # the policy set: 0.533021 before the interpolation bias was corrected on every grid (issue
    # 19 item 5), 3.6e-4 below 1601 nodes (0.5333846); now within 1e-6 of it
    assert abs(doc["mean_grid99"] - 0.533385) < 1e-5
    conv = doc["convergence"]
    assert {"half_spacing", "fine_quadrature", "fine_controls"} <= set(conv)
    fc = conv["fine_controls"]
    assert fc["control_levels"] == 41 and 0 < fc["max_abs_change"] < _refinement_tol(21)
    assert all(fc[name]["mean_change"] >= 0 for name in conv["sets"])
    assert doc["mc_cross_check"]["max_abs_z"] < 5
    with h5py.File(tmp_path / "solution.h5") as f:
        assert f["actions"].shape == (21, 1)


runner = CliRunner()


@pytest.mark.parametrize("levels", ["1", "-3", "x"])
def test_cli_bad_control_levels(tmp_path, levels):
    run = tmp_path / "r"
    result = runner.invoke(app, ["solve", "system=interval", f"control_levels={levels}",
                                 f"hydra.run.dir={run}"])
    assert result.exit_code == 2, result.output
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and "control_levels" in lines[0], result.stderr
    assert not run.exists()


def test_cli_montecarlo_optimal_with_control_levels(tmp_path, noisy):
    s, sols = noisy
    result = runner.invoke(app, ["montecarlo", "system=interval", "system.control_noise=0.5",
                                 "policy=optimal", "control_levels=21", "grid=grid19",
                                 "paths=2000", "plot=false", "threads=1",
                                 f"hydra.run.dir={tmp_path}", "--json"])
    assert result.exit_code == 0, result.output
    doc = json.loads(result.stdout)
    assert doc["policy"] == "optimal" and doc["system"]["control_grid"]["levels"] == 21
    with h5py.File(tmp_path / "montecarlo.h5") as f:
        assert f.attrs["policies"] == "optimal (DP greedy, 21 control levels)"
    v = sols[21].mean_on(s.eval_set("grid19"))
    assert abs(doc["mean"] - v) < 4 * doc["se_mean"] + 1e-3, (doc["mean"], v)
    # control_levels belongs to policy=optimal
    result = runner.invoke(app, ["montecarlo", "system=interval", "policy=nominal",
                                 "control_levels=21", "plot=false",
                                 f"hydra.run.dir={tmp_path / 'n'}"])
    assert result.exit_code == 2 and "policy=optimal" in result.stderr


def test_evaluate_references_the_control_grid(tmp_path, noisy):
    """A TD3 checkpoint is measured against the DP over the control box (11 levels per input by
    default, its continuous optimum); a DQN one against its actions unless control_levels is
    set, which then charges it the finite action set's loss."""
    from conftest import make_cfg

    from pirl_cli.jobs.evaluate import TD3_CONTROL_LEVELS, evaluate_checkpoint
    from pirl_cli.jobs.train import train

    s, sols = noisy
    tiny = ["system=interval", "system.control_noise=0.5", "tau=2.0", "episodes=4",
            "algorithm.learning_starts=8", "progress=false"]
    train(make_cfg(*tiny, "algorithm=td3_pirl"), tmp_path / "td3")
    train(make_cfg(*tiny), tmp_path / "dqn")
    cs = s.eval_set("grid19")
    kw = dict(paths=4, paths_policy=2, cache_dir=str(tmp_path / "cache"))

    td3 = evaluate_checkpoint(tmp_path / "td3" / "checkpoint.h5", **kw)
    assert td3["control_levels"] == TD3_CONTROL_LEVELS == 11
    assert td3["exact_mean"] == pytest.approx(sols[11].mean_on(cs), abs=1e-12)
    dqn = evaluate_checkpoint(tmp_path / "dqn" / "checkpoint.h5", **kw)
    assert dqn["control_levels"] is None
    assert dqn["exact_mean"] == pytest.approx(sols[None].mean_on(cs), abs=1e-12)
    fine = evaluate_checkpoint(tmp_path / "dqn" / "checkpoint.h5", control_levels=11, **kw)
    assert fine["exact_mean"] == pytest.approx(sols[11].mean_on(cs), abs=1e-12)
    assert fine["exact_mean"] > dqn["exact_mean"] + 1e-3
    with h5py.File(tmp_path / "dqn" / "evaluation.h5") as f:
        assert int(f.attrs["control_levels"]) == 11
