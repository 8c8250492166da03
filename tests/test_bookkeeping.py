"""Ensemble bookkeeping (issue 11, part 1): every number a ``num_seeds=K`` run records is what
K separate runs with seeds ``seed + k`` record, through resume, snapshots, periodic checkpoints
and evaluation; a start state outside the safe set is an unsafe episode, as in Monte Carlo."""

from __future__ import annotations

import copy
import shutil

import h5py
import numpy as np
import pytest
import torch
from conftest import ConstantDrift, make_cfg

from pirl_cli.jobs.train import build_trainer, train

# a run long enough to pass learning_starts, the epsilon schedule (to eps_min after ~300
# steps) and part of the cosine learning-rate schedule
BASE = ("progress=false", "checkpoint_every=1000", "algorithm.learning_starts=32",
        "algorithm.eps_decay=1e-2", "algorithm.eps_min=0.05", "algorithm.lr_final=1e-5",
        "algorithm.lr_decay_episodes=20")
MEMBER_STATE = ("weights", "target", "optim", "replay", "rng", "env", "counters")


def _train(path, *overrides, on_progress=None):
    ov = list(overrides)
    return train(make_cfg(*BASE, *ov), path, overrides=ov, on_progress=on_progress)


def _resume(path, ckpt, *overrides):
    ov = [f"resume={ckpt}", *overrides]
    return train(make_cfg(*ov), path, overrides=ov)


def _metrics(run) -> tuple[dict, np.ndarray]:
    """``metrics.h5``'s tables ``[K, E]`` and each member's record count ``[K]``."""
    with h5py.File(run / "metrics.h5", "r") as f:
        table = {c: f["episodes"][c][()] for c in f["episodes"]}
        counts = f["counts"][()] if "counts" in f else np.full(
            table["return"].shape[0], table["return"].shape[1])
    return table, counts


def _member_table(run, k: int) -> dict:
    table, counts = _metrics(run)
    return {c: v[k, :counts[k]] for c, v in table.items()}


def _assert_tables_equal(a: dict, b: dict, what: str) -> None:
    assert a.keys() == b.keys()
    for c in a:
        np.testing.assert_array_equal(a[c], b[c], err_msg=f"{what}: column {c}")


def _member_datasets(path, k: int) -> dict[str, np.ndarray]:
    """Every per-member dataset of a checkpoint's training state, row ``k``."""
    out = {}
    with h5py.File(path, "r") as f:
        def visit(name, obj):
            if isinstance(obj, h5py.Dataset) and name.split("/")[0] in MEMBER_STATE:
                out[name] = obj[()][k] if obj.ndim else obj[()]
        f.visititems(visit)
    return out


def _assert_member_state_equal(path_a, ka: int, path_b, kb: int) -> None:
    a, b = _member_datasets(path_a, ka), _member_datasets(path_b, kb)
    assert a.keys() == b.keys()
    for name in a:
        if name == "counters/global_step":
            continue  # one shared step counter per process, not a member's state
        np.testing.assert_array_equal(a[name], b[name], err_msg=name)


def test_resume_of_an_ensemble_equals_straight_and_standalone_runs(tmp_path):
    """K = 4: episodes=15, then resume to 30, gives per member the metrics (every column) and
    the final state (weights, target network, Adam, replay, streams) of a straight 30-episode
    run and of the standalone runs with seeds seed + k."""
    _train(tmp_path / "straight", "num_seeds=4", "seed=3", "episodes=30")
    _train(tmp_path / "first", "num_seeds=4", "seed=3", "episodes=15")
    _resume(tmp_path / "resumed", tmp_path / "first" / "checkpoint.h5", "episodes=30")
    table, counts = _metrics(tmp_path / "resumed")
    assert counts.tolist() == [30] * 4 and table["return"].shape == (4, 30)
    for k in range(4):
        _train(tmp_path / f"solo{k}", "num_seeds=1", f"seed={3 + k}", "episodes=30")
        solo = _member_table(tmp_path / f"solo{k}", 0)
        _assert_tables_equal(_member_table(tmp_path / "straight", k), solo, f"straight {k}")
        _assert_tables_equal(_member_table(tmp_path / "resumed", k), solo, f"resumed {k}")
        _assert_member_state_equal(tmp_path / "resumed" / "checkpoint.h5", k,
                                   tmp_path / f"solo{k}" / "checkpoint.h5", 0)
        _assert_member_state_equal(tmp_path / "straight" / "checkpoint.h5", k,
                                   tmp_path / f"solo{k}" / "checkpoint.h5", 0)
    assert int(table["updates"].sum()) > 0


def test_periodic_checkpoint_keeps_every_members_records(tmp_path):
    """A periodic checkpoint taken while members are at different episode counts holds every
    record of every member, and resuming from it continues each member exactly."""
    run = tmp_path / "straight"
    mid = tmp_path / "mid.h5"

    def grab(trainer):
        if not mid.exists() and (run / "checkpoint.h5").exists():
            shutil.copy(run / "checkpoint.h5", mid)

    _train(run, "num_seeds=4", "seed=1", "episodes=30", "checkpoint_every=10",
           on_progress=grab)
    with h5py.File(mid, "r") as f:
        episodes = f["episodes"][()]
        records = f["metrics/counts"][()]
    assert episodes.min() == 10 and len(set(episodes.tolist())) > 1, episodes
    assert records.tolist() == episodes.tolist()
    _resume(tmp_path / "resumed", mid, "episodes=30")
    for k in range(4):
        _assert_tables_equal(_member_table(tmp_path / "resumed", k),
                             _member_table(run, k), f"member {k}")


def test_a_finished_member_is_frozen():
    """Once member k has its episodes it takes no environment step, no replay write, no
    update and no random draw, until every member is done."""
    cfg = make_cfg(*BASE, "num_seeds=2", "seed=0", "tau_D=0.5")
    tr = build_trainer(cfg)
    episodes = 8
    while not bool((tr.episodes_done >= episodes).any()):
        tr.step(episodes)
    k = int(torch.nonzero(tr.episodes_done >= episodes)[0])
    frozen = {name: v.clone() for name, v in (
        ("x", tr.x[k]), ("n", tr.steps_left[k]), ("size", tr.replay.size[k]),
        ("ptr", tr.replay.ptr[k]),
        ("ep_return", tr.ep_return[k]), ("ep_length", tr.ep_length[k]),
        ("theta", tr.theta[k].detach()), ("epsilon", tr.epsilon[k]))}
    pos = copy.copy(tr.streams.pos)
    gen_state = tr.streams.generators[k].get_state().clone()
    steps = 0
    while int(tr.episodes_done.min()) < episodes:
        tr.step(episodes)
        steps += 1
    assert steps > 0, "both members finished in the same step; pick another seed"
    now = {"x": tr.x[k], "n": tr.steps_left[k], "size": tr.replay.size[k], "ptr": tr.replay.ptr[k],
           "ep_return": tr.ep_return[k], "ep_length": tr.ep_length[k],
           "theta": tr.theta[k].detach(), "epsilon": tr.epsilon[k]}
    for name, v in frozen.items():
        assert torch.equal(v, now[name]), name
    assert tr.streams.pos[k] == pos[k]
    assert torch.equal(tr.streams.generators[k].get_state(), gen_state)
    assert len(tr.records[k]) == episodes


def test_snapshots_hold_every_member_at_exactly_E_episodes(tmp_path):
    _train(tmp_path / "ens", "num_seeds=4", "seed=2", "episodes=14", "snapshots=[6,10]")
    for E in (6, 10):
        snap = tmp_path / "ens" / f"checkpoint_ep{E}.h5"
        with h5py.File(snap, "r") as f:
            assert f["episodes"][()].tolist() == [E] * 4
            assert f["metrics/counts"][()].tolist() == [E] * 4
    for k in (0, 3):
        _train(tmp_path / f"solo{k}", "num_seeds=1", f"seed={2 + k}", "episodes=14",
               "snapshots=[6,10]")
        for E in (6, 10):
            _assert_member_state_equal(tmp_path / "ens" / f"checkpoint_ep{E}.h5", k,
                                       tmp_path / f"solo{k}" / f"checkpoint_ep{E}.h5", 0)


def test_an_interrupted_snapshot_completes_on_resume(tmp_path):
    """A run stopped while some members have passed a snapshot's E and others have not saves
    the members cut out so far (``.checkpoint_epE.partial.h5``, a subset of the seeds); its
    resume takes them and completes ``checkpoint_epE.h5`` equal to a straight run's."""
    import os
    import signal

    E, run = 8, tmp_path / "stopped"

    def stop_midway(trainer):
        done = trainer.episodes_done
        if int(done.min()) < E <= int(done.max()):
            os.kill(os.getpid(), signal.SIGINT)  # the run's handler: finish the step, save

    _train(tmp_path / "straight", "num_seeds=3", "seed=4", "episodes=12", f"snapshots=[{E}]")
    _train(run, "num_seeds=3", "seed=4", "episodes=12", f"snapshots=[{E}]",
           on_progress=stop_midway)
    partial = run / f".checkpoint_ep{E}.partial.h5"
    assert partial.exists() and not (run / f"checkpoint_ep{E}.h5").exists()
    _resume(run, run / "checkpoint.h5", "episodes=12")
    assert not partial.exists()
    for k in range(3):
        _assert_member_state_equal(run / f"checkpoint_ep{E}.h5", k,
                                   tmp_path / "straight" / f"checkpoint_ep{E}.h5", k)


def test_resume_from_an_ensemble_snapshot(tmp_path):
    _train(tmp_path / "straight", "num_seeds=3", "seed=4", "episodes=20", "snapshots=[8]")
    _resume(tmp_path / "resumed", tmp_path / "straight" / "checkpoint_ep8.h5", "episodes=20")
    for k in range(3):
        _assert_tables_equal(_member_table(tmp_path / "resumed", k),
                             _member_table(tmp_path / "straight", k), f"member {k}")


def test_a_start_outside_the_safe_set_is_an_unsafe_episode():
    """omega_D reaching outside C: an episode that starts unsafe is one terminal transition
    with reward 0 (its value is 0, as Monte Carlo counts it); safe starts run as before. The
    drift pulls unsafe starts back into C, so an unchecked start would go on."""
    cfg = make_cfg(*BASE, "num_seeds=1", "tau_D=0.5")
    system = ConstantDrift(c=-5.0, x2_0=0.0, omega_D=[[0.0, 0.0], [0.6, 1.4]])
    tr = build_trainer(cfg, system)
    episodes = 40
    while int(tr.episodes_done.min()) < episodes:
        tr.step(episodes)
    size = int(tr.replay.size[0])
    s, r, done = tr.replay.s[0, :size], tr.replay.r[0, :size], tr.replay.done[0, :size]
    h = s[:, 0]
    starts = torch.isclose(h, torch.tensor(0.5))  # first state of each episode (h = tau_D)
    unsafe_start = starts & (s[:, 2] >= 1.0)
    safe_start = starts & (s[:, 2] < 1.0)
    assert int(unsafe_start.sum()) > 0 and int(safe_start.sum()) > 0
    assert torch.all(r[unsafe_start] == 0) and torch.all(done[unsafe_start])
    recs = tr.records[0]
    # episodes are in order: the i-th start belongs to the i-th record
    order = torch.nonzero(starts).flatten().tolist()
    for i, idx in enumerate(order[:episodes]):
        ret, safe, length = recs[i][:3]
        if bool(unsafe_start[idx]):
            assert (ret, safe, length) == (0.0, 0.0, 1), (i, recs[i])
    # the same states under Monte Carlo: probability 0 from an unsafe start
    from pirl_cli.truth.montecarlo import constant_policy, safety_probability

    p, _ = safety_probability(system, constant_policy(system, 0.0),
                              torch.tensor([[0.0, 1.2], [0.0, 0.7]]), 2, 10,
                              generator=torch.Generator().manual_seed(0))
    assert p.tolist() == [0.0, 1.0]


# evaluation sets whose sizes are not multiples of 16 states (110 and 10001): before the
# aligned batches, member k's block of such a batch started 4 or 8 bytes off a 64-byte boundary
ODD_SETS = ("+system.evaluation.sets.odd110={grid: [[-1.2, 1.2, 11], [-0.9, 0.9, 10]]}",
            "+system.evaluation.sets.odd10001={grid: [[-1.5, 1.5, 73], [-1.2, 1.2, 137]]}",
            "system.evaluation.critic=odd110", "system.evaluation.policy=odd10001")


def test_evaluation_streams_are_per_member(tmp_path):
    """Member k of an ensemble gets exactly the Monte Carlo numbers of its standalone run, on
    sets of 110 and 10001 states, after training that did update (past learning_starts)."""
    from pirl_cli.jobs.evaluate import evaluate_checkpoint

    _train(tmp_path / "ens", "num_seeds=2", "seed=6", "episodes=12", "tau_D=1.0", *ODD_SETS)
    _train(tmp_path / "solo", "num_seeds=1", "seed=7", "episodes=12", "tau_D=1.0", *ODD_SETS)
    with h5py.File(tmp_path / "ens" / "checkpoint.h5", "r") as f:
        assert int(np.min(f["counters"]["updates"][()])) > 0
    kw = dict(paths=20, paths_paper100=2, exact=False, seed=3)
    ens = evaluate_checkpoint(tmp_path / "ens" / "checkpoint.h5", **kw)
    solo = evaluate_checkpoint(tmp_path / "solo" / "checkpoint.h5", **kw)
    assert np.asarray(solo["critic_grid"]["values"]).size == 110
    m1 = ens["members"][1]
    for key in ("critic_grid", "policy_mc_grid", "policy_mc_mean_odd10001"):
        np.testing.assert_array_equal(np.asarray(m1[key]), np.asarray(solo[key]), err_msg=key)
    # and a member's numbers do not depend on the members before it
    assert m1["policy_mc_grid"] != ens["members"][0]["policy_mc_grid"]


def test_reproduce_takes_system_and_horizon_from_the_runs(tmp_path):
    from pirl_cli.config import ConfigError
    from pirl_cli.reports.reproduce import runs_setup

    _train(tmp_path / "a", "episodes=1", "tau_D=0.5", "tau=1.0", "system.sigma=0.3")
    _train(tmp_path / "b", "episodes=1", "tau_D=0.5", "tau=1.0", "system.sigma=0.3")
    runs = [{"run_dir": str(tmp_path / d), "checkpoint": str(tmp_path / d / "checkpoint.h5")}
            for d in ("a", "b")]
    system, tau, n_steps = runs_setup(runs)
    assert system.sigma == 0.3 and tau == 1.0 and n_steps == 10
    _train(tmp_path / "c", "episodes=1", "tau_D=0.5", "tau=1.0", "system.sigma=0.2")
    runs.append({"run_dir": str(tmp_path / "c"),
                 "checkpoint": str(tmp_path / "c" / "checkpoint.h5")})
    with pytest.raises(ConfigError, match="system"):
        runs_setup(runs)
    _train(tmp_path / "d", "episodes=1", "tau_D=0.5", "tau=1.5", "system.sigma=0.3")
    runs[-1] = {"run_dir": str(tmp_path / "d"),
                "checkpoint": str(tmp_path / "d" / "checkpoint.h5")}
    with pytest.raises(ConfigError, match="tau"):
        runs_setup(runs)
