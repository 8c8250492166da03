"""Issue 22 item 8: help rendered as written (no console markup eats brackets), listing every
setting of each command."""

from __future__ import annotations

import pytest
from conftest import make_cfg
from typer.testing import CliRunner

from pirl_cli.cli import app
from pirl_cli.config import register_schema

register_schema()  # conf/config.yaml names the schema (as pirl_cli.jobs.tasks does)


def _help(*cmd: str) -> str:
    res = CliRunner().invoke(app, [*cmd, "--help"], terminal_width=80)
    assert res.exit_code == 0, res.output
    return res.output


def test_brackets_survive_and_lines_fit_80_columns():
    text = _help("evaluate")
    assert "max_a Q([tau, x], a)" in text and "CHECKPOINT [key=value ...] [--json]" in text
    assert "[out=DIR] [window=500]" in _help("compare")
    assert "[quick=true]" in _help("reproduce") and "[quick=true]" in _help("systems")
    for cmd in ("train", "evaluate", "montecarlo", "solve", "compare", "reproduce", "systems",
                "merge", "export", "plot"):
        assert max(len(line) for line in _help(cmd).splitlines()) <= 80, cmd


def test_train_help_lists_every_setting():
    cfg = make_cfg()
    text = _help("train")
    for key in cfg:
        assert f"{key}=" in text, key


@pytest.mark.parametrize("cmd,config", [("montecarlo", "montecarlo"), ("solve", "solve")])
def test_ground_truth_help_lists_every_setting(cmd, config):
    from hydra import compose, initialize_config_module

    with initialize_config_module("pirl_cli.conf", version_base="1.3"):
        cfg = compose(config)
    text = _help(cmd)
    for key in cfg:
        assert f"{key}=" in text, key


def test_evaluate_help_lists_every_setting():
    from pirl_cli.jobs.evaluation_settings import ALIASES, SETTINGS

    text = _help("evaluate")
    for key in [*SETTINGS, *ALIASES]:
        assert key in text, key
