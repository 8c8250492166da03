"""`pirl systems` end to end on a tiny budget (a subprocess, as a user runs it): the sweep over
experiments and algorithms, one row per (experiment, algorithm), the exact reference named in
each row, pictures and REPORT.md; bad settings are one line and exit 2."""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest
from conftest import invoke_cli, run_cli

from pirl_cli.reports.systems import Settings, _name, policy_paths, train_overrides


def test_train_overrides_sweep_experiments_and_algorithms(tmp_path):
    s = Settings(out=tmp_path, systems=("beard", "planar"), algorithms=("pirl", "td3_pirl"))
    cmd = train_overrides(s)
    assert "+experiment=beard,planar" in cmd and "algorithm=pirl,td3_pirl" in cmd
    assert "algorithm=pirl,td3_pirl" not in train_overrides(Settings(out=tmp_path))


def test_policy_paths_reach_the_standard_error():
    for size in (19, 1000, 6561):
        n = policy_paths(size)
        assert n >= 100 and 0.5 / (size * n) ** 0.5 <= 5e-4 + 1e-12


def test_systems_compares_algorithms_on_a_tiny_budget(tmp_path):
    out = tmp_path / "report"
    p = run_cli("systems", "systems=interval_noisy", "algorithms=pirl,td3_pirl", "seeds=2",
                "episodes=6", "paths=10", "paths_policy=2", "n_jobs=1", "control_levels=5",
                f"out={out}", "--json", timeout=600)
    assert p.returncode == 0, p.stderr[-2000:]
    doc = json.loads(p.stdout)
    rows = doc["rows"]
    assert [r["system"] for r in rows] == ["interval_noisy (pirl)", "interval_noisy (td3_pirl)"]
    assert [r["algorithm"] for r in rows] == ["pirl", "td3_pirl"]
    for r in rows:
        assert r["experiment"] == "interval_noisy" and r["members"] == 2
        assert r["reference"] == "dp over 5 control levels per input" and r["exact"]
        assert len(r["gap"]) == 2 and "ensemble_gap" in r
    text = (out / "REPORT.md").read_text()
    assert "| interval_noisy (td3_pirl) |" in text and "exact DP over 5 control levels" in text
    assert (out / "interval_noisy_td3_pirl_critic_truth_error.png").stat().st_size > 0
    # the time split: training, exact solutions, evaluation and its share of the wall time
    assert re.search(r"training [\d.]+ min, exact solutions [\d.]+ min \(cached after their "
                     r"first solve\), evaluation [\d.]+ min: \d+% of the wall time", text)
    # evaluations run costliest first: the TD3 ensemble (K^2 critic forwards) before the DQN
    from pirl_cli.jobs.critic import Critic
    from pirl_cli.reports.systems import evaluation_cost

    ckpts = {Critic.load(c).family: str(c) for c in (out / "runs").glob("*/checkpoint.h5")}
    assert sorted(ckpts) == ["dqn", "td3"]
    # a run directory per row, named after it: a merge=true rerun of some rows replaces only
    # their runs
    assert {Path(c).parent.name for c in ckpts.values()} == {"interval_noisy-pirl",
                                                             "interval_noisy-td3_pirl"}
    s = Settings(out=out, paths=10, paths_policy=2)
    assert evaluation_cost(ckpts["td3"], s) > evaluation_cost(ckpts["dqn"], s) > 0


@pytest.mark.parametrize("arg,needle", [("systems=nope", "unknown system 'nope'"),
                                        ("control_levels=1", "control_levels='1' is invalid"),
                                        ("seeds=0", "seeds='0' is invalid")])
def test_systems_bad_settings_are_one_line(tmp_path, arg, needle):
    p = invoke_cli("systems", arg, f"out={tmp_path}")
    assert p.returncode == 2 and needle in p.stderr, p.stderr
    assert len(p.stderr.strip().splitlines()) == 1


def _fake_row(name: str, mse: float) -> dict:
    return {"system": name, "problem": "safety", "reference": "dp", "exact": True,
            "episodes": 10, "wall_s": 1.0, "mse_critic_vs_exact": [mse, mse],
            "ensemble_mse_critic_vs_exact": mse, "met": True}


def test_merge_keeps_the_other_systems_rows_and_pictures(tmp_path):
    """``merge=true``: a rerun of some systems replaces their rows and pictures and keeps the
    others' verbatim; without it the report has the new rows only."""
    from pirl_cli.reports.systems import kept_from, write_report

    s = Settings(out=tmp_path, systems=("interval", "dubins", "dubins_reach"))
    old = [_fake_row("interval", 0.1), _fake_row("dubins", 0.2), _fake_row("dubins_reach", 0.3)]
    figs = [str(tmp_path / f"{r['system']}_critic_truth_error.png") for r in old]
    write_report(s, old, figs, 60.0, 30.0, 30.0)
    text = (tmp_path / "REPORT.md").read_text()
    rows, pics = kept_from(text, {"dubins"})
    assert list(rows) == ["interval", "dubins_reach"]
    assert pics == ["![interval_critic_truth_error](interval_critic_truth_error.png)",
                    "![dubins_reach_critic_truth_error](dubins_reach_critic_truth_error.png)"]
    s2 = Settings(out=tmp_path, systems=("dubins",), merge=True)
    write_report(s2, [_fake_row("dubins", 0.25)],
                 [str(tmp_path / "dubins_critic_truth_error.png")], 6.0, 3.0, 3.0)
    merged = (tmp_path / "REPORT.md").read_text()
    table = [ln for ln in merged.splitlines() if ln.startswith("| ") and "system" not in ln]
    # in the library's order
    assert [ln.split("|")[1].strip() for ln in table] == ["interval", "dubins", "dubins_reach"]
    assert "0.25" in table[1] and rows["interval"] in merged and rows["dubins_reach"] in merged
    assert "0.2 ±" not in merged and merged.count("![") == 3
    assert "kept from the previous report" in merged
    s3 = Settings(out=tmp_path, systems=("dubins",))
    write_report(s3, [_fake_row("dubins", 0.25)], [], 6.0, 3.0, 3.0)
    assert "interval" not in (tmp_path / "REPORT.md").read_text()


def test_merged_fine_grid_rows_follow_their_experiments(tmp_path):
    """make controls' second command (the ``_fine`` experiments, merge=true) puts each fine-grid
    DQN row right after its experiment's rows, not at the end of the table."""
    from pirl_cli.reports.systems import CONTROLS_FINE, EXPERIMENTS, write_report

    assert set(CONTROLS_FINE) <= set(EXPERIMENTS)
    assert all(f.removesuffix("_fine") in EXPERIMENTS for f in CONTROLS_FINE)
    algs = ("pirl", "td3_pirl")
    s = Settings(out=tmp_path, systems=("planar", "interval_noisy_c2"), algorithms=algs)
    rows = [dict(_fake_row(e, 0.1), system=f"{e} ({a})")  # td3_pirl's row first
            for e in ("planar", "interval_noisy_c2") for a in reversed(algs)]
    write_report(s, rows, [], 60.0, 30.0, 30.0)
    s2 = Settings(out=tmp_path, systems=("interval_noisy_c2_fine", "planar_fine"),
                  algorithms=("pirl",), merge=True)
    write_report(s2, [dict(_fake_row(e, 0.2), system=f"{e} (pirl)")
                      for e in ("interval_noisy_c2_fine", "planar_fine")], [], 6.0, 3.0, 3.0)
    table = [ln.split("|")[1].strip() for ln in (tmp_path / "REPORT.md").read_text().splitlines()
             if ln.startswith("| ") and "system" not in ln]
    assert table == ["planar (pirl)", "planar (td3_pirl)", "planar_fine (pirl)",
                     "interval_noisy_c2 (pirl)", "interval_noisy_c2 (td3_pirl)",
                     "interval_noisy_c2_fine (pirl)"]


def test_report_links_the_ablations_where_they_are(tmp_path):
    from pirl_cli.reports.systems import write_report

    s = Settings(out=tmp_path, systems=("interval",))
    write_report(s, [_fake_row("interval", 0.1)], [], 6.0, 3.0, 3.0)
    assert "ABLATION.md" not in (tmp_path / "REPORT.md").read_text()
    (tmp_path / "ABLATION.md").write_text("# ablations\n")
    write_report(s, [_fake_row("interval", 0.1)], [], 6.0, 3.0, 3.0)
    assert "[ABLATION.md](ABLATION.md)" in (tmp_path / "REPORT.md").read_text()


def test_row_names_carry_the_algorithm_whenever_algorithms_are_given(tmp_path):
    """A rerun of one algorithm (algorithms=td3_pirl, merge=true) must name its rows as the
    two-algorithm report did, or the merge keeps the stale rows next to the new ones."""
    assert _name("beard", "td3_pirl", Settings(out=tmp_path, algorithms=("td3_pirl",))) == \
        "beard (td3_pirl)"
    assert _name("beard", "pirl", Settings(out=tmp_path, algorithms=("pirl", "td3_pirl"))) == \
        "beard (pirl)"
    assert _name("beard", "pirl", Settings(out=tmp_path)) == "beard"


def test_a_run_is_labelled_with_the_algorithm_it_trained(tmp_path):
    """An experiment may choose its own algorithm (planar: td3_pirl): a run's label reads the
    algorithm from its saved config where no ``algorithm=`` override names it, and the report
    says which rows were not DQN-PIRL; an override still names it."""
    import yaml

    from pirl_cli.reports.systems import label, write_report

    run_dir = tmp_path / "planar-td3_pirl"
    (run_dir / ".hydra").mkdir(parents=True)
    (run_dir / ".hydra" / "overrides.yaml").write_text(yaml.safe_dump(["+experiment=planar"]))
    (run_dir / ".hydra" / "config.yaml").write_text(
        yaml.safe_dump({"algorithm": {"name": "td3_pirl"}}))
    run = {"run_dir": str(run_dir), "system": "planar"}
    s = Settings(out=tmp_path, systems=("planar",))
    assert label(run, s) == ("planar", "td3_pirl")
    (run_dir / ".hydra" / "overrides.yaml").write_text(
        yaml.safe_dump(["+experiment=planar", "algorithm=pirl"]))
    assert label(run, s) == ("planar", "pirl")
    rows = [dict(_fake_row("interval", 0.1), algorithm="pirl"),
            dict(_fake_row("planar", 0.001), algorithm="td3_pirl")]
    write_report(s, rows, [], 6.0, 3.0, 3.0)
    text = (tmp_path / "REPORT.md").read_text()
    assert "(DQN-PIRL, `algorithm=pirl`, except planar: `algorithm=td3_pirl`)" in text
    write_report(s, rows[:1], [], 6.0, 3.0, 3.0)
    assert "except" not in (tmp_path / "REPORT.md").read_text()


def test_target_verdict_needs_every_target_of_issue_20():
    """A row meets its targets only if each holds: with a DP the ensemble critic, the ensemble
    gap and the median member's gap; without one the advantage over the baseline and the critic
    against its own policy's Monte Carlo. Each failing alone turns the verdict."""
    from pirl_cli.reports.systems import TARGETS, met

    dp = {"exact": True, "mse_critic_vs_exact": [0.003] * 3, "ensemble_mse_critic_vs_exact": 0.002,
          "gap": [0.004, 0.008, 0.02], "ensemble_gap": 0.003}
    assert met(dp) is True
    assert met({**dp, "gap": [0.004, 0.0105, 0.02]}) is False  # the median member's 0.0105
    assert met({**dp, "ensemble_gap": -0.006}) is False
    worse = TARGETS["mse_critic_vs_exact"] * 1.01
    assert met({**dp, "ensemble_mse_critic_vs_exact": worse}) is False
    one = {"exact": True, "mse_critic_vs_exact": [0.002], "gap": [0.003]}  # K = 1: its own ensemble
    assert met(one) is True and met({**one, "gap": [0.006]}) is False
    mc = {"exact": False, "advantage": [0.0, 0.01], "ensemble_advantage": 0.006,
          "mse_critic_vs_mc": [0.003, 0.004], "ensemble_mse_critic_vs_mc": 0.0048}
    assert met(mc) is True
    assert met({**mc, "ensemble_mse_critic_vs_mc": 0.0052}) is False
    assert met({**mc, "ensemble_advantage": -0.001}) is False
    assert met({"exact": False, "advantage": [0.1, 0.2]}) is None  # no critic figure: no verdict
