"""The confirmation stage of the near-boundary check (issue 19, item 5): a failed set is
replicated on fresh paths, so a chance excursion of the Monte Carlo is not reported as a deficit
of the DP, and a real deficit still is."""

from __future__ import annotations

import copy

from test_dp_boundary import N, _plain, interpolant_only
from test_dp_systems import Point2

from pirl_cli.jobs.solve import boundary_check
from pirl_cli.truth import dp
from pirl_cli.truth.dp.confirm import confirm_boundary_check


def test_a_false_alarm_is_replicated_away_and_a_deficit_is_not(monkeypatch):
    point = Point2()
    sets = dp.boundary_sets(point, count=8)
    good = dp.solve(point, N, resolution=[31, 31])
    first = boundary_check(point, good, N, 4000, "euler", 0, sets=sets)
    assert first["passed"]
    # a set that failed by chance (marked so here): its replicate, on fresh paths, passes
    alarm = copy.deepcopy(first)
    alarm["sets"]["near_dC_faces"]["passed"] = False
    alarm["passed"] = False
    out = confirm_boundary_check(point, good, N, alarm, "euler", 0)
    faces = out["sets"]["near_dC_faces"]
    assert out["passed"] and faces["passed"] and faces["first_stage_passed"] is False
    rep = faces["confirmation"]
    assert rep["paths"] == 5 * 4000 and len(rep["mc"]) == 8
    assert rep["mc"] != first["sets"]["near_dC_faces"]["mc"]  # an independent stream
    assert "confirmation" not in out["sets"]["near_dC_curved"]  # passed sets are left alone
    # an under-resolved DP (plain fractions, the interpolant, h ~ 1.6 s) stays caught
    _plain(monkeypatch)
    bad = interpolant_only(dp.solve(point, N, resolution=[21, 21]))
    first = boundary_check(point, bad, N, 4000, "euler", 0, sets=sets)
    assert not first["passed"]
    out = confirm_boundary_check(point, bad, N, first, "euler", 0)
    assert not out["passed"]
    assert not out["sets"]["near_dC_curved"]["passed"]
    assert out["sets"]["near_dC_curved"]["confirmation"]["worst_family_margin"] < 0
