"""Issue 22 item 7: own-system YAMLs; every key explicit or its default echoed, a full noise
matrix accepted, every shape or target error one line naming the key; resume mismatches name
the differing keys only."""

from __future__ import annotations

import logging

import pytest
import torch
from conftest import REPO, make_cfg
from omegaconf import OmegaConf

from pirl_cli.errors import ConfigError
from pirl_cli.systems import build as build_mod
from pirl_cli.systems.build import build_system

BEARD = OmegaConf.to_container(OmegaConf.load(REPO / "conf" / "system" / "beard.yaml"))


def _err(spec) -> str:
    with pytest.raises(ConfigError) as exc:
        build_system(OmegaConf.create(spec))
    msg = str(exc.value)
    assert "\n" not in msg
    return msg


def test_target_errors_name_the_key_and_the_cause():
    no_target = {k: v for k, v in BEARD.items() if k != "_target_"}
    assert "system._target_ is not set" in _err(no_target)
    msg = _err({**BEARD, "_target_": "my_sytem.DoubleIntegrator"})
    assert "system._target_='my_sytem.DoubleIntegrator' cannot be imported" in msg
    assert "No module named 'my_sytem'" in msg  # the cause, not cut off
    msg = _err({**BEARD, "_target_": "pirl_cli.systems.beard.Bear"})
    assert "cannot be imported" in msg and "Bear" in msg
    assert "is not a pirl_cli.systems.System subclass" in _err(
        {**BEARD, "_target_": "collections.OrderedDict"})
    assert "system.sigmaa is not a parameter of pirl_cli.systems.beard.Beard" in _err(
        {**BEARD, "sigmaa": 0.3})


def test_a_noise_matrix_is_the_diffusion():
    S = [[0.2, 0.05], [0.0, 0.3]]
    system = build_system(OmegaConf.create({**BEARD, "sigma": S}))
    x = torch.tensor([[0.1, -0.2], [0.5, 0.3]], dtype=torch.float64)
    u = torch.zeros(2, 1, dtype=torch.float64)
    St = torch.tensor(S, dtype=torch.float64)
    assert torch.equal(system.diffusion(x, u), St.expand(2, 2, 2))
    assert system.sigma_diag is None and not system.has_closed_form
    assert system.describe()["sigma"] == S  # keys the DP cache and the checkpoint checks
    # one Euler--Maruyama step: x + dt f + sqrt(dt) S xi (docs/design.md §1), for every xi
    xi = torch.randn(2, 2, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    want = x + system.dt * system.drift(x, u) + system.dt ** 0.5 * xi @ St.T
    torch.testing.assert_close(system.step_euler(x, u, xi), want)
    # a diagonal matrix is beard's scalar noise: the same steps
    diag = build_system(OmegaConf.create({**BEARD, "sigma": [[0.2, 0.0], [0.0, 0.2]]}))
    ref = build_system(OmegaConf.create(BEARD))
    torch.testing.assert_close(diag.sigma_diag, ref.sigma_diag)
    torch.testing.assert_close(diag.step_euler(x, u, xi), ref.step_euler(x, u, xi))


def test_noise_matrix_shape_errors_are_one_line():
    msg = _err({**BEARD, "sigma": [[0.2, 0.0, 0.1], [0.0, 0.2, 0.1]]})
    assert "system.sigma" in msg and "2 x 3" in msg and "2 x 2" in msg
    assert "not supported between" not in msg
    assert "every row needs the same number" in _err({**BEARD, "sigma": [[0.2], [0.0, 0.2]]})


def test_class_defaults_are_echoed_once(caplog):
    build_mod._ECHOED.clear()
    spec = {k: v for k, v in BEARD.items() if k not in ("sigma", "actions", "omega_B")}
    with caplog.at_level(logging.WARNING, logger="pirl"):
        build_system(OmegaConf.create(spec))
        build_system(OmegaConf.create(spec))
    lines = [r.getMessage() for r in caplog.records if "class defaults" in r.getMessage()]
    assert len(lines) == 1
    for key in ("sigma=0.2", "actions=", "omega_B="):
        assert key in lines[0]
    caplog.clear()
    with caplog.at_level(logging.WARNING, logger="pirl"):
        build_system(OmegaConf.create(BEARD))  # every key given: nothing echoed
    assert not caplog.records


def test_resume_mismatch_names_the_differing_keys_only():
    from pirl_cli.jobs.checkpoint import merge_resume

    ckpt = make_cfg()
    cfg = make_cfg("system.sigma=0.3")
    with pytest.raises(ConfigError) as exc:
        merge_resume(cfg, ckpt, ["system=beard", "system.sigma=0.3"])
    msg = str(exc.value)
    assert "system.sigma=0.3 (the checkpoint's: 0.2)" in msg
    assert "omega_D" not in msg and len(msg) < 300
    cfg = make_cfg("system=interval")
    with pytest.raises(ConfigError) as exc:
        merge_resume(cfg, ckpt, ["system=interval"])
    assert "system.name='interval' (the checkpoint's: 'beard')" in str(exc.value)
    assert len(str(exc.value)) < 400
