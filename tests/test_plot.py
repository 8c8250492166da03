"""``pirl plot`` (issue 22 item 5): a run's figures redrawn from its saved files, axes named by the
system's ``state_names``, from a one-member evaluation as from an ensemble's."""

from __future__ import annotations

import h5py
import numpy as np
import pytest
from conftest import make_cfg, run_cli

import pirl_cli.plots as plots
from pirl_cli.jobs.evaluate import evaluate_checkpoint
from pirl_cli.jobs.plot import plot_run
from pirl_cli.jobs.train import train

NAMES = ("theta", "omega")  # pendulum's state_names (the default would be x_1, x_2)


@pytest.fixture(scope="module", params=[1, 2], ids=["one-member", "ensemble"])
def run(request, tmp_path_factory):
    d = tmp_path_factory.mktemp(f"plot{request.param}") / "run"
    train(make_cfg("progress=false", f"num_seeds={request.param}", "seed=3", "episodes=5",
                   "tau=0.5", "tau_D=0.5", "system=pendulum"), d)
    evaluate_checkpoint(d / "checkpoint.h5", paths=20, paths_policy=2)
    return d


@pytest.fixture
def captured(monkeypatch):
    """Every figure plot_run saves, by file name (the real files are written too)."""
    figs = {}
    real = plots.save_figure

    def save(fig, path):
        figs[path.name] = fig
        return real(fig, path)

    monkeypatch.setattr(plots, "save_figure", save)
    return figs


def test_every_figure_from_the_saved_files(run, tmp_path, captured):
    res = plot_run(run, out=tmp_path)
    names = sorted(p.rsplit("/", 1)[1] for p in res["figures"])
    assert names == ["critic.png", "error.png", "learning_curves.png", "policy.png",
                     "policy_mc.png", "truth.png"]
    for n in names:
        assert (tmp_path / n).stat().st_size > 0
    for n in ("critic.png", "error.png", "policy.png", "truth.png"):
        ax = captured[n].axes[0]
        assert (ax.get_xlabel(), ax.get_ylabel()) == NAMES, n


def test_maps_show_the_evaluations_arrays(run, tmp_path, captured):
    plot_run(run, out=tmp_path)
    with h5py.File(run / "evaluation.h5") as f:
        g, pick = (f["ensemble"], lambda a: a[()]) if "ensemble" in f else (f, lambda a: a[0])
        critic, exact = pick(g["critic_grid"]), pick(g["exact_grid"])
    for name, want in (("critic.png", critic), ("truth.png", exact),
                       ("error.png", critic - exact)):
        mesh = captured[name].axes[0].collections[0]
        # the heatmap is drawn in image order [x2, x1]: the transpose of the axis-order grid
        np.testing.assert_allclose(np.asarray(mesh.get_array()).reshape(want.T.shape), want.T,
                                   rtol=0, atol=1e-12)


def test_cli_plot_and_one_line_errors(run, tmp_path):
    p = run_cli("plot", str(run / "checkpoint.h5"), f"out={tmp_path}", "--json")
    assert p.returncode == 0, p.stderr
    assert (tmp_path / "critic.png").exists()
    for args, msg in (([str(tmp_path / "nothing")], "no such run directory"),
                      ([str(run), "window=0"], "window=0 is invalid"),
                      ([str(run), "size=3"], "unknown setting 'size'")):
        p = run_cli("plot", *args)
        assert p.returncode == 2 and msg in p.stderr, p.stderr
        assert len(p.stderr.strip().splitlines()) == 1
