"""The DP's settings as a typed record (issue 21, items 3 and 4): :class:`DPSettings` and
:func:`resolve_settings`, whose plain-data form is what solutions carry and the cache hashes."""

from __future__ import annotations

import dataclasses
import json

import pytest
from test_dp_systems import Point2, Ring

from pirl_cli.systems.dubins import Dubins
from pirl_cli.truth import dp
from pirl_cli.truth.dp.settings import OPTIONAL, DPSettings
from pirl_cli.truth.dp.solver import resolve_settings


def test_plain_form_round_trips_and_the_record_is_frozen():
    for system, kw in ((Point2(), {"resolution": [31, 31]}),
                       (Point2(reach=True), {"resolution": [31, 31]}), (Ring(0.3), {})):
        rec = resolve_settings(system, 4, **kw)
        plain = rec.as_dict()
        assert plain == dp.resolve(system, 4, **kw)
        assert DPSettings.from_dict({**plain, "solve_seconds": 1.0}) == rec
        assert json.loads(json.dumps(plain)) == json.loads(json.dumps(rec.as_dict()))
        assert all(plain[k] for k in OPTIONAL if k in plain)  # only where they apply
        with pytest.raises(dataclasses.FrozenInstanceError):
            rec.n_steps = 5
    ring = resolve_settings(Ring(0.0), 2)
    assert ring.periodic == [1] and ring.periodic_axes == [False, True]
    assert ring.spacing[1] == pytest.approx(2 * 3.141592653589793 / ring.resolution[1])


def test_cache_key_of_existing_solutions_is_kept():
    """The plain form is the one of before the record (issue 21: no change in behaviour), so
    a cache written before stays valid: dubins' solve at N = 20 on the grid that was its
    default then (109 x 109 x 88) is cached as ``dp-dubins-N20-936616029a44f5ae223e.h5`` by the
    code before the record. A change of the method that changes its settings (a new entry, a
    version, a default grid) changes the key, deliberately (planar's default gained ``sharpen``
    with issue 19 item 5: 6d42541e4ede739871ef before; the 3-D default grid became
    137 x 137 x 108 with the 2^21 node budget)."""
    assert dp.settings_key(dp.resolve(Dubins(), 20, resolution=[109, 109, 88])) == \
        "936616029a44f5ae223e"
    assert dp.resolve(Dubins(), 20)["resolution"] == [137, 137, 108]


def test_solution_settings_are_the_plain_form():
    sol = dp.solve(Point2(), 2, resolution=[21, 21])
    st = dict(sol.settings)
    assert st.pop("solve_seconds") >= 0
    assert st == dp.resolve(Point2(), 2, resolution=[21, 21])
