"""``pirl export`` (issue 22 item 6): the ensemble's safety estimate and policy as a TorchScript
module that a process without pirl loads and that matches pirl's own outputs bit for bit."""

from __future__ import annotations

import json
import subprocess
import sys
import sysconfig
from pathlib import Path

import numpy as np
import pytest
import torch
from conftest import make_cfg, run_cli

from pirl_cli.jobs.critic import Critic
from pirl_cli.jobs.export import example_inputs, export, reference
from pirl_cli.jobs.train import train

# a fresh interpreter that cannot import pirl: isolated (-I: no PYTHONPATH, no cwd, no user
# site) and without site (-S: no .pth files, so no editable-install finder); torch comes from
# the site-packages directory put on sys.path by hand
LOADER = r"""
import importlib.util, json, sys
sys.path.append(sys.argv[1])
assert importlib.util.find_spec("pirl_cli") is None, "pirl is importable"
import torch
m = torch.jit.load(sys.argv[2])
s = torch.load(sys.argv[3])
safety, control = m(s)
torch.save({"safety": safety, "control": control}, sys.argv[4])
print(json.dumps({"pirl_loaded": any(k.startswith("pirl") for k in sys.modules),
                  "dtypes": [str(safety.dtype), str(control.dtype)]}))
"""


@pytest.fixture(scope="module", params=["dqn", "td3"])
def run(request, tmp_path_factory):
    d = tmp_path_factory.mktemp(f"export-{request.param}") / "run"
    algo = ["algorithm=td3_pirl"] if request.param == "td3" else []
    train(make_cfg("progress=false", "num_seeds=3", "seed=1", "episodes=4", "tau=0.5",
                   "tau_D=0.5", *algo), d)
    return d / "checkpoint.h5"


def _load_without_pirl(tmp_path: Path, module: Path, s: torch.Tensor) -> dict:
    inp, out = tmp_path / "s.pt", tmp_path / "out.pt"
    torch.save(s, inp)
    site = sysconfig.get_paths()["purelib"]
    p = subprocess.run([sys.executable, "-I", "-S", "-c", LOADER, site, str(module), str(inp),
                        str(out)], cwd=tmp_path, capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr
    info = json.loads(p.stdout)
    assert not info["pirl_loaded"] and info["dtypes"] == ["torch.float64", "torch.float64"]
    return torch.load(out)


def test_exported_module_matches_pirl_without_pirl(run, tmp_path):
    res = export(run)
    assert Path(res["file"]) == run.with_name("policy.pt") and run.with_name("policy.pt").exists()
    critic = Critic.load(run)
    for rows in (1, 13, 500):  # batch sizes that are and are not multiples of the alignment
        s = example_inputs(critic, rows, seed=40 + rows)
        got = _load_without_pirl(tmp_path, run.with_name("policy.pt"), s)
        want_safety, want_control = reference(critic, s)
        assert got["safety"].shape == (rows,)
        assert got["control"].shape == (rows, critic.system.control_dim)
        assert torch.equal(got["safety"], want_safety)
        assert torch.equal(got["control"], want_control)
        # the control is the ensemble policy pirl simulates with the exact forward
        # (policy_forward=exact; h on the step grid n dt)
        n = torch.randint(0, 6, (rows,), generator=torch.Generator().manual_seed(rows))
        h = (n.to(critic.dtype) * critic.system.dt).double()  # as the policy computes h
        s_grid = torch.cat((h[:, None], s[:, 1:]), 1)
        got = _load_without_pirl(tmp_path, run.with_name("policy.pt"), s_grid)
        want = critic.policy("ensemble", "exact")(n, s[:, 1:]).double().numpy()
        np.testing.assert_array_equal(got["control"].numpy(), want)


@pytest.mark.parametrize("rank", ["q1", "value"])  # (K = 3 in 1-D: medoid = median)
def test_exported_td3_module_follows_the_ensemble_rank(run, tmp_path, rank):
    """``ensemble_rank=`` other than the default (median): the module's control is the
    ensemble policy under that rule (the critic's own), and the rule is recorded."""
    critic = Critic.load(run)
    if critic.family != "td3":
        pytest.skip("a DQN ensemble has one rule")
    res = export(run, out=tmp_path / f"{rank}.pt", ensemble_rank=rank)
    assert res["ensemble_rank"] == rank and critic.ensemble_rank == "median"
    s = example_inputs(critic, 200, seed=7)
    got = _load_without_pirl(tmp_path, Path(res["file"]), s)
    critic.ensemble_rank = rank
    assert torch.equal(got["control"], reference(critic, s)[1])
    critic.ensemble_rank = "median"
    assert not torch.equal(got["control"], reference(critic, s)[1])  # another rule


def test_safety_is_the_ensemble_critic_of_evaluate(run, tmp_path):
    """At h = tau on the critic set, the module's safety is evaluate's ensemble critic_grid."""
    from pirl_cli.jobs.evaluate import evaluate_checkpoint

    ev = evaluate_checkpoint(run, mc=False, exact=False)
    critic = Critic.load(run)
    es = critic.system.eval_set(ev["critic_set"]["name"])
    s = torch.cat((torch.full((es.starts.shape[0], 1), 0.5, dtype=torch.float64),
                   es.starts.double()), 1)
    got = _load_without_pirl(tmp_path, Path(export(run, out=tmp_path / "m.pt")["file"]), s)
    np.testing.assert_allclose(es.reshape(got["safety"].numpy()),
                               ev["ensemble"]["critic_grid"]["values"], rtol=0, atol=1e-12)


def test_cli_export_and_bad_settings(run, tmp_path):
    p = run_cli("export", str(run), f"out={tmp_path / 'x' / 'p.pt'}", "--json")
    assert p.returncode == 0, p.stderr
    assert json.loads(p.stdout)["file"] == str(tmp_path / "x" / "p.pt")
    assert (tmp_path / "x" / "p.pt").exists()
    p = run_cli("export", str(run), "format=tflite")
    assert p.returncode == 2 and "format='tflite' is invalid" in p.stderr
    assert len(p.stderr.strip().splitlines()) == 1
    p = run_cli("export", str(run), "colour=red")
    assert p.returncode == 2 and "unknown setting 'colour'" in p.stderr
    assert len(p.stderr.strip().splitlines()) == 1
    p = run_cli("export", str(run), "ensemble_rank=twins")
    assert p.returncode == 2 and "ensemble_rank='twins' is invalid" in p.stderr
    assert len(p.stderr.strip().splitlines()) == 1
