"""Collocation samplers and the physics weight's schedule (issue 20 item 3,
pirl_cli.learn.collocation), and the ``loss_bellman`` metrics column with files written before
it (pirl_cli.storage)."""

from __future__ import annotations

import math

import h5py
import numpy as np
import pytest
import torch
from conftest import make_cfg
from test_ensemble import _run, _same_records

from pirl_cli.config import train_settings
from pirl_cli.errors import ConfigError
from pirl_cli.learn import collocation as co
from pirl_cli.learn import problem
from pirl_cli.storage import METRIC_COLUMNS, arrays_to_records, read_metrics
from pirl_cli.systems.build import build_system

torch.set_num_threads(1)


def _system(name: str = "beard"):
    return build_system(make_cfg(f"system={name}").system)


def _u(*shape, seed=0):
    return torch.rand(*shape, generator=torch.Generator().manual_seed(seed),
                      dtype=torch.float64)


def _in_box(x: torch.Tensor, box) -> bool:
    lo, hi = box.lo.to(x.dtype), box.hi.to(x.dtype)
    return bool(((x >= lo) & (x <= hi)).all())


# --- the samplers' domains -----------------------------------------------------------------
@pytest.mark.parametrize("mode", ["uniform", "lhs", "boundary"])
def test_points_lie_in_their_domain(mode):
    system, tau, M = _system(), 2.0, 64
    n = system.state_dim
    u = _u(8, M, 1 + n)
    extra = _u(8, co.extra_uniforms(mode, M, 1 + n, co.n_band(M, 0.5), 16), seed=1)
    unit = co.unit_points(mode, system, u, extra, band_fraction=0.5, band_steps=3.0)
    assert unit.shape == u.shape and bool(((unit >= 0) & (unit <= 1)).all())
    s = problem.pde_points(system, tau, unit)
    assert bool(((s[..., 0] >= 0) & (s[..., 0] <= tau)).all())
    assert _in_box(s[..., 1:], system.omega_P)


def test_lhs_has_one_point_per_stratum_per_coordinate():
    M, d = 37, 4
    unit = co.lhs_unit(_u(5, M, d), _u(5, M, d, seed=1))
    strata = torch.floor(unit * M).long()
    for b in range(5):
        for j in range(d):
            assert strata[b, :, j].sort().values.tolist() == list(range(M))
    # ties among the permutation's keys still give a permutation
    tied = co.lhs_unit(_u(1, M, d), torch.zeros(1, M, d))
    assert torch.floor(tied * M).long()[0, :, 0].sort().values.tolist() == list(range(M))


def test_replay_points_are_near_buffer_states_and_in_omega_P():
    system = _system("planar")
    n, M = system.state_dim, 200
    lo, hi = system.omega_P.lo.double(), system.omega_P.hi.double()
    states = system.omega_P.from_unit(_u(2, 50, n)).double()
    size = torch.tensor([50, 7])
    idx_u, xi = co.replay_draws(_u(2, M * (1 + 2 * n), seed=2), M, n)
    fallback = torch.full((2, M, n), 0.25, dtype=torch.float64)
    jitter = 0.01
    x = co.replay_points(system, states, size, idx_u, xi, jitter, fallback)
    assert _in_box(x, system.omega_P)
    for k in range(2):
        # the nearest stored state of the member's filled part, in units of the jitter's std
        d = ((x[k, :, None] - states[k, None, :int(size[k])]).abs() / (jitter * (hi - lo)))
        assert float(d.amax(-1).amin(-1).max()) < 6.0
    # no jitter: exactly stored states (clipped into omega_P); an empty memory: the fallback
    x0 = co.replay_points(system, states, size, idx_u, torch.zeros_like(xi), 0.0, fallback)
    for k in range(2):
        stored = states[k, :int(size[k])]
        assert bool((x0[k, :, None] == stored[None]).all(-1).any(-1).all())
    empty = co.replay_points(system, states, torch.tensor([0, 3]), idx_u, xi, jitter, fallback)
    assert torch.equal(empty[0], fallback[0]) and not torch.equal(empty[1], fallback[1])


@pytest.mark.parametrize("name", ["beard", "planar", "reach1d"])
def test_boundary_band_points_satisfy_the_band_definition(name):
    system = _system(name)
    n, M, R, k = system.state_dim, 64, 16, 3.0
    nb = co.n_band(M, 0.5)
    u = _u(6, M, 1 + n)
    extra = _u(6, co.extra_uniforms("boundary", M, 1 + n, nb, R), seed=3)
    unit = co.unit_points("boundary", system, u, extra, band_fraction=0.5, band_steps=k)
    x = system.omega_P.from_unit(unit[..., 1:])
    band = co.in_band(system, x[:, :nb], k)
    assert float(band.double().mean()) > 0.95  # the first-in-band candidate almost always
    # each band point is a candidate: the first in the band, else the closest inside C \ T
    cand = torch.cat((u[:, :nb, None], extra.reshape(6, nb, R - 1, 1 + n)), dim=-2)
    xc = system.omega_P.from_unit(cand[..., 1:])
    inside, ratio = co.band_ratio(system, xc)
    ok = inside & (ratio <= k)
    for b in range(6):
        for i in range(nb):
            if bool(ok[b, i].any()):
                j = int(torch.nonzero(ok[b, i])[0])
            elif bool(inside[b, i].any()):
                j = int(torch.where(inside[b, i], ratio[b, i], math.inf).argmin())
            else:
                j = 0
            assert torch.equal(unit[b, i], cand[b, i, j])
    assert torch.equal(unit[:, nb:], u[:, nb:])  # the rest: uniform
    # the band by hand on beard: |x2| < 1, d = 1 - |x2|, r = max_a |f| dt + 0.2 sqrt(2 dt)
    if name == "beard":
        xb = x[:, :nb][band]
        x1, x2 = xb[:, 0], xb[:, 1]
        r = torch.stack([torch.hypot(-x1**3 - x2, x1 + x2 + a) for a in
                         (-1.0, -0.5, 0.0, 0.5, 1.0)]).amax(0) * 0.1 + 0.2 * math.sqrt(0.2)
        assert bool((1.0 - x2.abs() <= k * r + 1e-12).all())


def test_boundary_band_falls_back_to_the_closest_candidate():
    system = _system("beard")
    # two candidates, both deep inside (x2 = 0): the one with the smaller ratio is chosen
    u = torch.tensor([[[0.5, 0.5, 0.5]]], dtype=torch.float64)  # x = (0, 0)
    extra = torch.tensor([[[[0.5, 0.9, 0.5]]]], dtype=torch.float64)  # x1 = 1.2: faster
    out = co.boundary_unit(system, u, extra, 1, 1e-3)
    _, ratio = co.band_ratio(system, system.omega_P.from_unit(
        torch.cat((u[:, :, None], extra), dim=-2)[..., 1:]))
    want = 0 if ratio[0, 0, 0] <= ratio[0, 0, 1] else 1
    assert torch.equal(out[0, 0], torch.cat((u[0, 0, None], extra[0, 0]))[want])


# --- runs: member k is its standalone run in every mode --------------------------------------
MODES = ("uniform", "lhs", "replay", "boundary")
SMALL = ("algorithm.batch_bellman=8", "algorithm.bellman_nodes=3", "algorithm.batch_pde=16")


@pytest.mark.parametrize("mode", MODES)
def test_member_equals_standalone_run_for_each_collocation(mode):
    extra = (*SMALL, f"algorithm.collocation={mode}", "algorithm.physics=both",
             "algorithm.weight_schedule=sigmoid", "algorithm.weight_schedule_center=30",
             "algorithm.weight_schedule_width=10")
    ens = _run(4, *extra, "num_seeds=2", "seed=3")
    solo = _run(4, *extra, "num_seeds=1", "seed=4")
    assert int(ens.updates.min()) > 0
    assert _same_records(ens.records[1], solo.records[0])
    assert torch.equal(ens.theta[1], solo.theta[0])
    assert torch.equal(ens.theta_hat[1], solo.theta_hat[0])
    bel = METRIC_COLUMNS.index("loss_bellman")
    assert all(r[bel] > 0 for r in ens.records[1] if r[-1] > 0)


def test_modes_differ_and_uniform_ignores_the_other_keys():
    base = _run(3, *SMALL, "num_seeds=1")
    inert = _run(3, *SMALL, "num_seeds=1", "algorithm.collocation=uniform",
                 "algorithm.collocation_jitter=0.3", "algorithm.collocation_band_fraction=0.9",
                 "algorithm.weight_schedule=constant", "algorithm.weight_schedule_center=7")
    assert _same_records(base.records[0], inert.records[0])
    assert torch.equal(base.theta, inert.theta)
    bel = METRIC_COLUMNS.index("loss_bellman")
    assert all(r[bel] == 0 for r in base.records[0] if r[-1] > 0)  # physics=pde: no term
    for mode in ("lhs", "boundary"):
        other = _run(3, *SMALL, "num_seeds=1", f"algorithm.collocation={mode}")
        assert not torch.equal(base.theta, other.theta)


def test_sigmoid_schedule_weights_match_the_formula():
    t = torch.tensor([0, 500, 1000, 1500, 5000])
    got = co.schedule_factor("sigmoid", t, 1000.0, 250.0)
    want = [1.0 / (1.0 + math.exp(-(v - 1000.0) / 250.0)) for v in t.tolist()]
    assert got.tolist() == pytest.approx(want, rel=1e-15)
    assert co.schedule_factor("constant", t, 1000.0, 250.0) is None
    # the trainer's weights per member at its own update count
    tr = _run(1, *SMALL, "num_seeds=2", "algorithm.physics=both", "lam=0.01",
              "algorithm.bellman_weight=2", "algorithm.weight_schedule=sigmoid",
              "algorithm.weight_schedule_center=1000", "algorithm.weight_schedule_width=250",
              "dtype=float64")
    tr.updates = torch.tensor([500, 1500])
    lam, wb = tr._weights()
    s = [1.0 / (1.0 + math.exp(-(v - 1000.0) / 250.0)) for v in (500, 1500)]
    assert lam.tolist() == pytest.approx([0.01 * v for v in s], rel=1e-14)
    assert wb.tolist() == pytest.approx([2.0 * v for v in s], rel=1e-14)


# --- config errors ---------------------------------------------------------------------------
@pytest.mark.parametrize("overrides,key", [
    (("algorithm.collocation=sobol",), "algorithm.collocation"),
    (("algorithm.weight_schedule=linear",), "algorithm.weight_schedule"),
    (("algorithm.collocation=replay", "algorithm.collocation_jitter=-0.1"),
     "algorithm.collocation_jitter"),
    (("algorithm.collocation=boundary", "algorithm.collocation_band_fraction=1.5"),
     "algorithm.collocation_band_fraction"),
    (("algorithm.collocation=boundary", "algorithm.collocation_band_steps=0"),
     "algorithm.collocation_band_steps"),
    (("algorithm.collocation=boundary", "algorithm.collocation_band_candidates=0"),
     "algorithm.collocation_band_candidates"),
    (("algorithm.weight_schedule=sigmoid", "algorithm.weight_schedule_width=0"),
     "algorithm.weight_schedule_width"),
    (("algorithm=td3_pirl", "algorithm.collocation=lhs"), "algorithm.collocation"),
    (("algorithm=td3_pirl", "algorithm.weight_schedule=sigmoid"), "algorithm.weight_schedule"),
])
def test_config_errors_are_one_line(overrides, key):
    with pytest.raises(ConfigError) as info:
        train_settings(make_cfg(*overrides))
    msg = str(info.value)
    assert "\n" not in msg and msg.startswith(f"{key}=")


# --- files from before loss_bellman ----------------------------------------------------------
def _strip_bellman(path, group: str) -> None:
    """Make ``path`` look written before the ``loss_bellman`` column (and, in a checkpoint,
    before the Bellman partial sum)."""
    with h5py.File(path, "r+") as f:
        del f[f"{group}episodes/loss_bellman"]
        if "columns" in f.attrs:
            f.attrs["columns"] = ",".join(c for c in METRIC_COLUMNS if c != "loss_bellman")
        if "counters" in f:
            el = f["counters/ep_loss"][()]
            del f["counters/ep_loss"]
            f.create_dataset("counters/ep_loss", data=np.delete(el, 3, axis=1))


def test_old_metrics_without_loss_bellman_still_load(tmp_path):
    from pirl_cli.jobs.plot import plot_learning_curves
    from pirl_cli.jobs.train import train

    ov = ["episodes=3", "tau_D=0.5", "progress=false", "algorithm.learning_starts=4"]
    train(make_cfg(*ov), tmp_path / "a", overrides=ov)
    new, _ = read_metrics(tmp_path / "a" / "metrics.h5")
    _strip_bellman(tmp_path / "a" / "metrics.h5", "")
    _strip_bellman(tmp_path / "a" / "checkpoint.h5", "metrics/")
    tables, counts = read_metrics(tmp_path / "a" / "metrics.h5")
    assert counts.tolist() == [3] and np.isnan(tables["loss_bellman"]).all()
    for c in METRIC_COLUMNS:
        if c != "loss_bellman":
            np.testing.assert_array_equal(tables[c], new[c])
    recs = arrays_to_records({**tables, "counts": counts})
    assert len(recs[0]) == 3 and len(recs[0][0]) == len(METRIC_COLUMNS)
    plot_learning_curves(tmp_path / "curves.png", tmp_path / "a" / "metrics.h5", 2)
    # resume: the old episodes keep NaN, the new ones are recorded
    ov2 = [f"resume={tmp_path / 'a' / 'checkpoint.h5'}", "episodes=5", "progress=false"]
    assert train(make_cfg(*ov2), tmp_path / "b", overrides=ov2)["episodes"] == 5
    tables, _ = read_metrics(tmp_path / "b" / "metrics.h5")
    col = tables["loss_bellman"][0]
    assert np.isnan(col[:3]).all() and (col[3:] == 0).all()
