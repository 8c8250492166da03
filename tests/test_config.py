"""Config composition (Hydra compose API) and validation."""

from __future__ import annotations

import pytest
from conftest import make_cfg

from pirl_cli.config import ConfigError, paper_lambda, validate_train


def test_defaults_are_the_papers():
    cfg = make_cfg()
    assert cfg.system.name == "beard" and cfg.system.dt == 0.1 and cfg.system.sigma == 0.2
    assert list(cfg.network.hidden) == [32, 32, 32] and cfg.network.activation == "tanh"
    assert cfg.tau == 2.0 and cfg.tau_D == 2.0 and cfg.mu == 1.0
    assert cfg.episodes == 5000
    a = cfg.algorithm
    assert (a.batch_data, a.batch_pde, a.batch_boundary) == (64, 128, 64)  # tuned |S_P|
    p = make_cfg("algorithm=pirl_paper").algorithm
    assert (p.batch_data, p.batch_pde, p.batch_boundary) == (64, 64, 64)  # the paper's
    assert a.replay_capacity == 10000 and a.eta == 1e-3
    assert validate_train(cfg)["lam"] == 1e-2


@pytest.mark.parametrize("tau_D, lam", [(2.0, 1e-2), (1.5, 5e-3), (1.0, 3e-3)])
def test_paper_lambda_per_data_horizon(tau_D, lam):
    cfg = make_cfg("algorithm=pirl_paper", f"tau_D={tau_D}")
    assert validate_train(cfg)["lam"] == pytest.approx(lam)
    assert paper_lambda(tau_D) == pytest.approx(lam)
    assert validate_train(make_cfg("lam=null", f"tau_D={tau_D}"))["lam"] == pytest.approx(lam)
    # the tuned default: 1e-2 at every data horizon, the boundary conditions on every action
    assert validate_train(make_cfg(f"tau_D={tau_D}"))["lam"] == 1e-2
    assert make_cfg().algorithm.boundary_actions == "all"
    assert cfg.algorithm.boundary_actions == "greedy" and cfg.algorithm.lr_final is None


def test_explicit_lam_wins():
    assert validate_train(make_cfg("tau_D=1.0", "lam=0.02"))["lam"] == 0.02


@pytest.mark.parametrize("algo, lam, mu, reward", [
    ("dqn", 0.0, 0.0, "sparse"), ("reward_shaping", 0.0, 0.0, "shaped"),
    ("pirl", 1e-2, 1.0, "sparse"),
])
def test_algorithm_variants(algo, lam, mu, reward):
    cfg = make_cfg(f"algorithm={algo}")
    d = validate_train(cfg)
    assert d["lam"] == lam and cfg.mu == mu and cfg.algorithm.reward == reward


def test_boundary_only_variant():
    cfg = make_cfg("lam=0")
    assert validate_train(cfg)["lam"] == 0.0 and cfg.mu == 1.0


@pytest.mark.parametrize("override, key", [
    ("tau=0", "tau"), ("tau_D=-1", "tau_D"), ("mu=-0.5", "mu"), ("num_seeds=0", "num_seeds"),
    ("algorithm.lr=0", "algorithm.lr"), ("network.activation=relu", "network.activation"),
    ("algorithm.batch_boundary=1", "algorithm.batch_boundary"), ("dtype=float16", "dtype"),
    ("system.dt=-0.1", "system"), ("algorithm.boundary_actions=some", "algorithm.boundary_actions"),
    ("algorithm.boundary_lateral=1.5", "algorithm.boundary_lateral"),
])
def test_invalid_values_name_their_key(override, key):
    with pytest.raises(ConfigError) as err:
        validate_train(make_cfg(override))
    assert str(err.value).startswith(key)


# a system's documented default (pirl systems): experiment -> its system
SYSTEM_EXPERIMENTS = {"interval": "interval", "reach1d": "reach1d", "pendulum": "pendulum",
                      "dubins": "dubins", "dubins_reach": "dubins_reach", "cartpole": "cartpole",
                      "planar": "planar", "beard": "beard", "interval_noisy": "interval",
                      "interval_noisy_c1": "interval", "interval_noisy_c2": "interval",
                      "planar_noisy": "planar", "interval_noisy_fine": "interval",
                      "interval_noisy_c1_fine": "interval", "interval_noisy_c2_fine": "interval",
                      "planar_fine": "planar", "planar_noisy_fine": "planar"}


def _experiments() -> list[str]:
    from conftest import REPO

    return sorted(p.stem for p in (REPO / "conf" / "experiment").glob("*.yaml"))


@pytest.mark.parametrize("name", _experiments())
def test_every_experiment_config_composes_and_validates(name):
    """Every +experiment, every value of its sweep: composed with Hydra (as a multirun would,
    launcher included) and validated as a training config."""
    from hydra import compose as hydra_compose
    from hydra import initialize_config_module

    with initialize_config_module("pirl_cli.conf", version_base="1.3"):
        full = hydra_compose("config", overrides=[f"+experiment={name}"],
                             return_hydra_config=True)
    assert full.num_seeds == 8  # 8 seeds, as one ensemble per setting
    params = full.hydra.sweeper.params or {}
    if name in SYSTEM_EXPERIMENTS:  # a system's documented default: one setting
        assert full.system.name == SYSTEM_EXPERIMENTS[name] and not params
        validate_train(make_cfg(f"+experiment={name}"))
        return
    assert params, f"experiment {name} sweeps nothing"
    values = {k: str(v).split(",") for k, v in params.items()}
    for key, vals in values.items():
        for v in vals:
            cfg = make_cfg(f"+experiment={name}", f"{key}={v}")
            validate_train(cfg)
    assert str(full.hydra.launcher._target_).endswith("JoblibLauncher")


def test_fine_grid_experiments_train_dqn_pirl_whatever_their_parent_chooses():
    """A ``*_fine`` experiment refines DQN's action grid, so it trains DQN-PIRL even where the
    experiment it extends chooses TD3-PIRL (planar, issue 20)."""
    fine = [e for e in _experiments() if e.endswith("_fine")]
    assert "planar_fine" in fine
    for name in fine:
        assert make_cfg(f"+experiment={name}").algorithm.name == "pirl", name
    assert make_cfg("+experiment=planar").algorithm.name == "td3_pirl"


def test_systems_report_experiments_are_the_documented_defaults():
    from pirl_cli.reports.systems import EXPERIMENTS

    assert set(EXPERIMENTS) == set(SYSTEM_EXPERIMENTS)


def test_train_settings_are_the_typed_reading_of_the_config():
    """The trainers' settings (issue 21): one frozen dataclass per algorithm family, read once
    from the validated config."""
    import dataclasses

    from pirl_cli.config import train_settings
    from pirl_cli.learn.settings import DQNSettings, TD3Settings

    s = train_settings(make_cfg("tau_D=1.0", "num_seeds=3", "seed=4"))
    assert isinstance(s, DQNSettings) and not isinstance(s, TD3Settings)
    assert s.seeds == (4, 5, 6) and s.lam == 1e-2 and s.data_steps == 10
    assert s.boundary_all_actions and s.batch_pde == 128 and s.lr_final == 1e-5
    with pytest.raises(dataclasses.FrozenInstanceError):
        s.lam = 0.0  # type: ignore[misc]
    t = train_settings(make_cfg("algorithm=td3_pirl"))
    assert isinstance(t, TD3Settings) and t.presquash_penalty == 1.0
    # issue 23's defaults (conf/algorithm/td3_pirl.yaml): the Bellman term, no boundary term,
    # the grid's max of the twins' mean, clipped, eta 5e-3
    assert (t.physics, t.mu, t.target_max_grid, t.target_min_weight, t.clip_targets, t.eta) == \
        ("bellman", 0.0, True, 0.0, True, 5e-3)
    assert t.target_levels == 11 and t.bellman_rule == "cubature3"
    plain = train_settings(make_cfg("algorithm=td3"))  # TD3 without any physics term
    assert (plain.physics, plain.lam, plain.mu) == ("pde", 0.0, 0.0)
    with pytest.raises(ConfigError, match="algorithm.policy_delay"):
        train_settings(make_cfg("algorithm=td3_pirl", "algorithm.policy_delay=0"))
