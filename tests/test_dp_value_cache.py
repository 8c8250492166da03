"""The value cache beside a cached DP solution (issue 22 item 3): ``Psi*`` on named sets read
without the solution, recomputed whenever the starts, the settings or the file do not match."""

from __future__ import annotations

import numpy as np
import torch

from pirl_cli.systems.interval import Interval
from pirl_cli.truth.dp import solve_cached
from pirl_cli.truth.dp.storage import cache_path, values_cached


def _sets(system):
    return {n: system.eval_set(n).starts for n in system.eval_names()[:2]}


def test_values_come_from_the_cache_and_equal_the_solution(tmp_path):
    system = Interval()
    sets = _sets(system)
    v1, sol = values_cached(system, 4, sets, cache_dir=tmp_path)
    assert sol is not None  # first time: solved (and cached)
    want = solve_cached(system, 4, cache_dir=tmp_path)
    for name, starts in sets.items():
        np.testing.assert_array_equal(v1[name], want.value(4, starts).double().numpy())
    v2, sol2 = values_cached(system, 4, sets, cache_dir=tmp_path)
    assert sol2 is None  # second time: the solution was not read
    for name in sets:
        np.testing.assert_array_equal(v2[name], v1[name])


def test_other_starts_settings_or_a_bad_file_are_recomputed(tmp_path):
    system = Interval()
    sets = _sets(system)
    values_cached(system, 4, sets, cache_dir=tmp_path)
    name = next(iter(sets))
    moved = {name: sets[name] + 0.01}
    v, sol = values_cached(system, 4, moved, cache_dir=tmp_path)
    assert sol is not None
    np.testing.assert_array_equal(v[name], sol.value(4, moved[name]).double().numpy())
    # another horizon is another solution, with its own values
    v5, sol5 = values_cached(system, 5, sets, cache_dir=tmp_path)
    assert sol5 is not None  # not the 4-step file's values
    v4_again = values_cached(system, 4, sets, cache_dir=tmp_path)[0][name]
    assert not np.array_equal(v5[name], v4_again)
    # a corrupt value file is recomputed, not trusted
    side = cache_path(system, 4, tmp_path)[0].with_suffix(".values.h5")
    side.write_bytes(b"not hdf5")
    v4, sol4 = values_cached(system, 4, sets, cache_dir=tmp_path)
    assert sol4 is not None
    np.testing.assert_array_equal(v4[name], sol4.value(4, sets[name]).double().numpy())


def test_evaluate_reads_the_same_exact_values_from_the_cache(tmp_path):
    from conftest import make_cfg

    from pirl_cli.jobs.evaluate import evaluate_checkpoint
    from pirl_cli.jobs.train import train

    run = tmp_path / "run"
    train(make_cfg("progress=false", "system=interval", "episodes=3", "tau=0.4", "tau_D=0.4"),
          run)
    kw = dict(paths=2, paths_policy=1, cache_dir=str(tmp_path / "cache"))
    first = evaluate_checkpoint(run / "checkpoint.h5", **kw)
    side = list((tmp_path / "cache").glob("*.values.h5"))
    assert len(side) == 1
    second = evaluate_checkpoint(run / "checkpoint.h5", **kw)
    assert first["exact_grid"] == second["exact_grid"]
    assert first["exact_mean"] == second["exact_mean"]
    torch.testing.assert_close(torch.tensor(first["exact_mean"]),
                               torch.tensor(float(np.mean(first["exact_grid"]["values"]))))
