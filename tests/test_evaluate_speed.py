"""The fast evaluation (issue 22 item 3) changes no number: the members' lockstep Monte Carlo
(:func:`safety_probabilities`, one batched network forward per block) gives every member exactly
its standalone :func:`safety_probability`, and the block size (``chunk``) changes nothing."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from conftest import make_cfg

from pirl_cli.jobs.critic import Critic
from pirl_cli.jobs.train import train
from pirl_cli.learn.rng import derived_generator
from pirl_cli.truth import montecarlo as mc

ALGORITHMS = {"dqn": (), "td3": ("algorithm=td3_pirl",)}


@pytest.fixture(scope="module", params=sorted(ALGORITHMS))
def critic(request, tmp_path_factory):
    """A 3-member checkpoint of each family (a few episodes: any weights will do)."""
    run = tmp_path_factory.mktemp("speed") / request.param
    cfg = make_cfg(*ALGORITHMS[request.param], "progress=false", "num_seeds=3", "seed=6",
                   "episodes=6", "tau=0.5", "tau_D=0.5")
    train(cfg, run)
    return Critic.load(run / "checkpoint.h5")


def _gens(critic, tag):
    return [derived_generator("mc", 0, "member", s, tag) for s in critic.seeds]


@pytest.mark.parametrize("integrator", ["euler", "rk4"])
def test_lockstep_members_equal_their_standalone_runs(critic, integrator):
    es = critic.system.eval_set("eval10")
    # small batches and blocks: paths span batches, blocks are padded (members differ in
    # how many paths survive), a block boundary falls inside a start's paths
    kw = dict(integrator=integrator, substeps=2, batch_size=700, dtype=torch.float64)
    got = mc.safety_probabilities(critic.system, critic.members_policy(), es.starts, 5, 23,
                                  generators=_gens(critic, "x"), chunk=96, **kw)
    for k, (p, se) in enumerate(got):
        want_p, want_se = mc.safety_probability(critic.system, critic.policy(k), es.starts, 5,
                                                23, generator=_gens(critic, "x")[k], chunk=None,
                                                **kw)
        np.testing.assert_array_equal(p, want_p)
        np.testing.assert_array_equal(se, want_se)
    # the members are different policies: their estimates are not all one array
    assert any(not np.array_equal(got[0][0], g[0]) for g in got[1:])


def test_chunk_changes_nothing(critic):
    es = critic.system.eval_set("paper100")
    runs = [mc.safety_probability(critic.system, critic.policy("ensemble"), es.starts, 5, 3,
                                  generator=derived_generator("chunk", 1), chunk=c)[0]
            for c in (None, 8192, 1000, 17)]
    for r in runs[1:]:
        np.testing.assert_array_equal(r, runs[0])
    assert 0 < runs[0].mean() < 1  # a non-trivial estimate (some paths fail, some survive)


def test_bad_chunk_and_generators():
    from pirl_cli.systems.beard import Beard

    sys_ = Beard()
    pol = mc.constant_policy(sys_, 0.0)
    with pytest.raises(ValueError, match="chunk"):
        mc.safety_probability(sys_, pol, torch.zeros(2, 2), 3, 2,
                              generator=torch.Generator(), chunk=0)
    with pytest.raises(ValueError, match="generator"):
        mc.safety_probabilities(sys_, lambda n, x: torch.zeros(x.shape[0], x.shape[1], 1),
                                torch.zeros(2, 2), 3, 2, generators=[])
