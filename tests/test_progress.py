"""Issue 22 item 2: every command talks (progress with a count and an ETA on stderr, result
tables without --json, one clean JSON document with it, run logs that hold the log lines)."""

from __future__ import annotations

import io
import json
import logging
import re

from conftest import run_cli

from pirl_cli.progress import Progress, wanted

COUNT = re.compile(r"\b(\d+)/(\d+)\b")
ETA = re.compile(r"ETA \d+:\d\d:\d\d")


def test_progress_lines_without_a_terminal():
    """progress=true on a pipe: plain lines with done/total and an ETA (the first, then at most
    one per interval, and the last); null (auto) and false: nothing."""
    out = io.StringIO()
    with Progress("work", 4, setting=True, stream=out, interval_s=3600.0, unit="items") as bar:
        for k in range(1, 5):
            bar.update(k, f"step {k}")
    lines = out.getvalue().splitlines()
    assert [COUNT.search(ln).groups() for ln in lines] == [("1", "4"), ("4", "4")]
    assert all(ETA.search(ln) for ln in lines) and "items (25%)" in lines[0]
    for setting in (None, "auto", False, "false"):
        quiet = io.StringIO()
        Progress("work", 4, setting=setting, stream=quiet).update(2)
        assert quiet.getvalue() == ""
    assert wanted("yes", io.StringIO()) and not wanted(None, io.StringIO())


def test_the_run_log_gets_every_tenth_even_when_quiet(tmp_path):
    """progress=false keeps stderr quiet; the run's log file (a FileHandler of the root
    logger, as Hydra's job logging sets up) still gets a line at every tenth of the work."""
    log = tmp_path / "train.log"
    handler = logging.FileHandler(log)
    logging.getLogger().addHandler(handler)
    try:
        err = io.StringIO()
        with Progress("train", 20, setting=False, stream=err, unit="episodes") as bar:
            for k in range(1, 21):
                bar.update(k)
    finally:
        logging.getLogger().removeHandler(handler)
        handler.close()
    assert err.getvalue() == ""
    lines = log.read_text().splitlines()
    assert [COUNT.search(ln).groups() for ln in lines] == [(str(k), "20")
                                                           for k in range(2, 21, 2)]


class _Terminal(io.StringIO):
    def isatty(self) -> bool:
        return True


def test_the_live_bar_fits_80_columns(monkeypatch):
    """On a terminal: the label, the bar, done/total and the ETA within 80 columns; only the
    info text is shortened."""
    monkeypatch.setenv("COLUMNS", "80")
    out = _Terminal()
    with Progress("train", 5000, setting=None, stream=out) as bar:
        assert bar.live
        bar.update(1234, "return 0.812 eps 0.12 " + "x" * 80)
    last = [ln for ln in out.getvalue().replace("\r", "\n").splitlines() if "1234" in ln][-1]
    text = re.sub(r"\x1b\[[0-9;?]*[a-zA-Z]", "", last)
    assert "train" in text and "1234/5000" in text and "ETA" in text and "return 0.8" in text
    assert len(text.rstrip()) <= 80


def test_a_nested_task_stays_quiet_under_a_live_bar():
    """A campaign's bar (reproduce, systems) and an evaluation it runs in the same process:
    rich allows one live display, so the inner one shows nothing (and does not fail)."""
    outer_out, inner_out = _Terminal(), _Terminal()
    with Progress("systems", 3, setting=True, stream=outer_out) as outer:
        with Progress("evaluate", 5, setting=True, stream=inner_out) as inner:
            assert outer.live and not inner.enabled
            inner.update(5)
        outer.update(1)
    assert inner_out.getvalue() == ""
    with Progress("after", 2, setting=True, stream=_Terminal()) as again:
        assert again.live  # the outer bar is gone: a new one may show


def test_train_progress_log_and_json(tmp_path):
    run = tmp_path / "run"
    p = run_cli("train", "episodes=2", "tau=0.5", "tau_D=0.5", "progress=true",
                f"hydra.run.dir={run}", "--json")
    assert p.returncode == 0, p.stderr
    doc = json.loads(p.stdout)  # stdout: exactly one JSON document
    assert doc["episodes"] == 2
    counts = [m.groups() for m in COUNT.finditer(p.stderr)]
    assert ("2", "2") in counts and ETA.search(p.stderr), p.stderr
    log = (run / "train.log").read_text()
    assert "pirl train: 1 member(s)" in log and "train: 2/2 episodes" in log


def test_montecarlo_states_its_cost_shows_progress_and_prints_a_table(tmp_path):
    run = tmp_path / "mc"
    p = run_cli("montecarlo", "policy=nominal", "paths=3", "tau=0.5", "grid=eval10",
                "plot=false", "progress=true", "threads=1", f"hydra.run.dir={run}")
    assert p.returncode == 0, p.stderr
    assert re.search(r"memory about [\d,]+ [KM]iB", p.stderr) and "time about" in p.stderr
    assert ("300", "300") in [m.groups() for m in COUNT.finditer(p.stderr)]  # 100 x 3 paths
    assert ETA.search(p.stderr)
    # without --json: the estimate per policy with its SE, and where the file is
    assert "nominal" in p.stdout and "mean Psi" in p.stdout
    assert f"results: {run / 'montecarlo.h5'}" in p.stdout
    assert "memory about" in (run / "montecarlo.log").read_text()


def test_solve_states_its_grid_shows_progress_and_prints_a_table(tmp_path):
    run = tmp_path / "dp"
    p = run_cli("solve", "system=interval", "tau=0.5", "cache=false", "plot=false",
                "progress=true", "threads=1", f"hydra.run.dir={run}")
    assert p.returncode == 0, p.stderr
    assert "pirl solve: interval, grid" in p.stderr and "memory about" in p.stderr
    # the time, stated once the first backward step is done (before the other 4)
    assert re.search(r"the first of 5 backward steps took [\d.]+ s: about \d+ s in all",
                     p.stderr), p.stderr
    assert ("5", "5") in [m.groups() for m in COUNT.finditer(p.stderr)]  # 5 steps of dt 0.1
    assert ETA.search(p.stderr)
    assert "mean Psi*" in p.stdout and f"solution: {run / 'solution.h5'}" in p.stdout
    assert "solve: 5/5 steps" in (run / "solve.log").read_text()


def test_solve_says_a_cached_solution_needs_no_time(tmp_path):
    cache = tmp_path / "cache"
    for i in range(2):
        p = run_cli("solve", "system=interval", "tau=0.3", "cache=true", f"cache_dir={cache}",
                    "plot=false", "progress=false", "threads=1",
                    f"hydra.run.dir={tmp_path / str(i)}")
        assert p.returncode == 0, p.stderr
    assert "time: none, the solution is cached" in p.stderr, p.stderr
    assert "backward steps took" not in p.stderr


def test_compare_table_fits_80_columns(tmp_path, capsys):
    """17 metrics of 2 groups: a column per group, one row per metric, nothing cut to '…'."""
    from pirl_cli.reports.compare import print_comparison

    stat = {"n": 3, "mean": 0.12345, "std": 0.0123, "median": 0.1234}
    names = [f"metric_with_a_long_name_{i}" for i in range(17)]
    result = {"group_keys": ["algorithm.name"], "files": ["out/comparison.md"],
              "groups": [{"label": f"algorithm={a}", "seeds": 3, "stale": 0, "runs": ["r"],
                          **{n: stat for n in names}} for a in ("dqn", "pirl")]}
    print_comparison(result, width=80)
    out = capsys.readouterr().out
    assert max(len(line) for line in out.splitlines()) <= 80
    assert "…" not in out
    assert all(n in out for n in names) and "0.1235 ± 0.012 (median 0.1234)" in out


def test_evaluate_table_of_eight_members_fits_80_columns(capsys):
    """``pirl evaluate``'s table of a K = 8 checkpoint: at 80 columns the members' median, min
    and max beside the ensemble (nothing cut to '…'); on a wide terminal a column per member."""
    from pirl_cli.jobs.evaluation_report import print_evaluation

    def est(k):
        return {"member": k, "seed": 2000 + k, "critic_mean": 0.5 + 0.01 * k,
                "policy_mc_mean": 0.7 - 0.01 * k, "mse_critic_vs_mc": 0.001 * (k + 1),
                "mse_critic_vs_mc_all_states": 0.002, "policy_mc_mean_sample1000": 0.6,
                "advantage_over_baseline_sample1000": -0.2 + 0.01 * k}
    ens = {k: v for k, v in est(0).items() if k not in ("member", "seed")}
    ens["critic_mean"] = 0.98765
    result = {"members": [est(k) for k in range(8)], "ensemble": ens, "system": "cartpole",
              "problem": "safety", "tau": 2.0, "integrator": "euler", "paths": 1000,
              "paths_policy": 100, "critic_set": {"name": "slice_theta"},
              "policy_set": {"name": "sample1000"}, "critic_set_scored_states": 441,
              "critic_set_states": 441, "exact": "state dimension > 3",
              "evaluation_file": "run/evaluation.h5"}
    print_evaluation(result, width=80)
    out = capsys.readouterr().out
    assert max(len(line) for line in out.splitlines()) <= 80
    assert "…" not in out and "member 7" not in out
    # median, min, max of the members' critic means 0.50 .. 0.57, and the ensemble's own
    assert "0.5350" in out and "0.5000" in out and "0.5700" in out and "0.9877" in out
    assert "over the 8 members" in out
    print_evaluation(result, width=200)
    wide = capsys.readouterr().out
    assert "member 7" in wide and "2007" in wide and "0.5700" in wide and "…" not in wide
