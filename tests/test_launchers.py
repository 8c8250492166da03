"""Sweeps through Hydra's cluster launchers (issue 14): submitit_local, SLURM (a fake one: sbatch,
srun, sacct and scontrol stand-ins that run the jobs here), Ray, the one-line error for a launcher
whose extra is missing, and the requeue of a preempted job from its checkpoint.

Every sweep here is ``seed=5,6 episodes=400 tau_D=0.5`` (a few seconds per run), compared with
the same sweep under the basic launcher: identical metrics.h5 tables and checkpoint.h5 datasets.
"""

from __future__ import annotations

import importlib.util
import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import h5py
import numpy as np
import pytest
from conftest import REPO, make_cfg, run_cli

from pirl_cli.config import ConfigError
from pirl_cli.jobs.launchers import EXTRAS, SubmititJob, missing_extra
from pirl_cli.jobs.train import train


def _installed(*modules: str) -> bool:
    return all(importlib.util.find_spec(m) is not None for m in modules)


needs_submitit = pytest.mark.skipif(
    not _installed("submitit", "hydra_plugins.hydra_submitit_launcher"),
    reason="the slurm extra is not installed: pip install 'pirl-cli[slurm]'")
needs_ray = pytest.mark.skipif(
    not _installed("ray", "hydra_plugins.hydra_ray_launcher"),
    reason="the ray extra is not installed: pip install 'pirl-cli[ray]'")

SWEEP = ("-m", "seed=5,6", "episodes=400", "tau_D=0.5", "checkpoint_every=50")


def _datasets(path: Path) -> dict[str, np.ndarray]:
    """Every dataset of an HDF5 file, by name."""
    out: dict[str, np.ndarray] = {}
    with h5py.File(path, "r") as f:
        f.visititems(lambda name, obj: out.__setitem__(name, obj[()])
                     if isinstance(obj, h5py.Dataset) else None)
    return out


def _assert_same_runs(sweep: Path, reference: Path) -> None:
    for n in ("0", "1"):
        for name in ("metrics.h5", "checkpoint.h5"):
            a, b = _datasets(sweep / n / name), _datasets(reference / n / name)
            assert sorted(a) == sorted(b), name
            for key in a:
                assert np.array_equal(a[key], b[key], equal_nan=a[key].dtype.kind == "f"), \
                    f"{n}/{name}:{key}"
        for name in ("result.json", ".hydra/config.yaml", ".hydra/overrides.yaml"):
            assert (sweep / n / name).exists(), name


def _sweep(tmp: Path, *args: str, cwd: Path | None = None, env: dict | None = None,
           timeout: float = 300) -> tuple[Path, dict]:
    sweep = tmp / "sweep"
    p = subprocess.run([sys.executable, "-m", "pirl_cli", "train", *SWEEP, *args,
                        f"hydra.sweep.dir={sweep}", "--json"], cwd=cwd or REPO,
                       capture_output=True, text=True, timeout=timeout,
                       env=dict(env or os.environ, PYTHONUNBUFFERED="1"))
    assert p.returncode == 0, p.stderr[-3000:]
    doc = json.loads(p.stdout)
    assert [r["run_dir"] for r in doc["runs"]] == [str(sweep / "0"), str(sweep / "1")]
    return sweep, doc


@pytest.fixture(scope="module")
def basic(tmp_path_factory) -> Path:
    """The reference: the sweep under Hydra's basic launcher (one run after the other)."""
    return _sweep(tmp_path_factory.mktemp("basic"))[0]


# --- every launcher gives the same numbers ---------------------------------------------------
def test_joblib_gives_the_same_numbers(basic, tmp_path):
    sweep, _ = _sweep(tmp_path, "hydra/launcher=joblib", "hydra.launcher.n_jobs=2")
    _assert_same_runs(sweep, basic)


@needs_submitit
def test_submitit_local_sweep_of_two_runs(basic, tmp_path):
    sweep, doc = _sweep(tmp_path, "hydra/launcher=submitit_local")
    _assert_same_runs(sweep, basic)
    assert all(not r["interrupted"] and r["episodes"] == 400 for r in doc["runs"])
    assert any((sweep / ".submitit").iterdir())  # submitit's job files and logs
    p = run_cli("compare", str(sweep), f"out={tmp_path / 'cmp'}", "--json")
    assert p.returncode == 0, p.stderr  # pirl compare reads the sweep as any other
    assert len(json.loads(p.stdout)["groups"]) == 1


@needs_ray
def test_ray_sweep_gives_the_same_numbers(basic, tmp_path):
    sweep, _ = _sweep(tmp_path, "hydra/launcher=ray", "+hydra.launcher.ray.init.num_cpus=2",
                      "+hydra.launcher.ray.init.include_dashboard=false")
    _assert_same_runs(sweep, basic)


@needs_submitit
def test_montecarlo_and_solve_sweeps_under_submitit_local(tmp_path):
    mc = ("montecarlo", "-m", "seed=0,1", "grid=eval10", "paths=20", "tau=0.5", "plot=false")
    solve = ("solve", "-m", "tau=0.5,1.0", "resolution=121", "plot=false",
             f"cache_dir={tmp_path / 'cache'}")
    for args in (mc, solve):
        docs = {}
        for launcher in ("basic", "submitit_local"):
            p = run_cli(*args, f"hydra/launcher={launcher}",
                        f"hydra.sweep.dir={tmp_path / args[0] / launcher}", "--json")
            assert p.returncode == 0, p.stderr[-3000:]
            docs[launcher] = json.loads(p.stdout)["runs"]
        assert len(docs["basic"]) == 2
        key = "mean" if args[0] == "montecarlo" else "mean_eval10"
        for a, b in zip(docs["basic"], docs["submitit_local"], strict=True):
            assert 0 < a[key] < 1 and a[key] == b[key]


# --- preemption: save, requeue, continue exactly ---------------------------------------------
def _task_pids(marker: str) -> list[int]:
    """Processes running a submitit job whose command line contains ``marker``."""
    pids = []
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            cmd = (d / "cmdline").read_bytes().split(b"\0")
        except OSError:
            continue
        if b"submitit.core._submit" in cmd and any(marker.encode() in c for c in cmd):
            pids.append(int(d.name))
    return pids


def _preempt_sweep(tmp: Path, *args: str, env: dict | None = None) -> tuple[Path, dict, str]:
    """Run the sweep and send submitit's preemption signal (USR2) to run 0's job once it has
    written its first periodic checkpoint; ``(sweep dir, JSON, job logs)``."""
    base = tmp / "s"
    # a sweep dir with a timestamp: the requeued attempt must land in the same one
    proc = subprocess.Popen(
        [sys.executable, "-m", "pirl_cli", "train", *SWEEP, *args,
         f"hydra.sweep.dir={base}/${{now:%H-%M-%S-%f}}", "--json"],
        cwd=tmp, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        env=dict(env or os.environ, PYTHONUNBUFFERED="1"))
    t0, sent = time.monotonic(), False
    try:
        while proc.poll() is None and not sent:
            assert time.monotonic() - t0 < 120, "run 0 wrote no checkpoint"
            if list(base.glob("*/0/checkpoint.h5")):
                job0 = _job_pid_of_run0(base, _task_pids(str(base)))
                if job0 is not None:
                    os.kill(job0, signal.SIGUSR2)
                    sent = True
            time.sleep(0.05)
        out, err = proc.communicate(timeout=300)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert sent, "the sweep ended before the signal was sent"
    assert proc.returncode == 0, err[-3000:]
    (sweep,) = base.iterdir()  # one sweep dir: the requeued attempt found the same one
    logs = "".join(p.read_text() for p in sorted(sweep.glob(".submitit/*/*.err")))
    return sweep, json.loads(out), logs


def _job_pid_of_run0(base: Path, pids: list[int]) -> int | None:
    """The job process whose open files include run 0's log (Hydra opens RUN_DIR/train.log)."""
    for pid in pids:
        try:
            fds = list((Path("/proc") / str(pid) / "fd").iterdir())
        except OSError:
            continue
        for fd in fds:
            try:
                target = os.readlink(fd)
            except OSError:
                continue
            if target.startswith(str(base)) and target.endswith("/0/train.log"):
                return pid
    return None


def _check_requeued(sweep: Path, doc: dict, logs: str, basic: Path) -> None:
    assert "interrupted by signal 12 after" in logs  # saved on the signal
    assert "checkpoint saved to" in logs
    assert "Requeued job" in logs
    assert logs.count("pirl: continuing from") == 1
    done = int(logs.split("pirl: continuing from")[1].split(" episodes done")[0].split()[-1])
    assert 50 <= done < 400  # it stopped mid-run ...
    assert [r["episodes"] for r in doc["runs"]] == [400, 400]  # ... and finished in the requeue
    assert not any(r["interrupted"] for r in doc["runs"])
    _assert_same_runs(sweep, basic)  # exactly as the straight runs


@needs_submitit
def test_preempted_submitit_local_job_is_requeued_and_continues_exactly(basic, tmp_path):
    sweep, doc, logs = _preempt_sweep(tmp_path, "hydra/launcher=submitit_local")
    _check_requeued(sweep, doc, logs, basic)


@pytest.mark.slow
@needs_submitit
def test_cancelled_job_is_an_error_and_the_same_sweep_continues_it(basic, tmp_path):
    """SIGTERM alone (scancel, no USR2 after it): the run saves, waits for a USR2 that does not
    come, and is reported as an error (exit 2), not as finished; the same command with the same
    sweep dir then continues it from its checkpoint, and finishes run 1 at once."""
    sweep = tmp_path / "sweep"
    cmd = [sys.executable, "-m", "pirl_cli", "train", *SWEEP, "hydra/launcher=submitit_local",
           f"hydra.sweep.dir={sweep}", "--json"]
    proc = subprocess.Popen(cmd, cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)
    t0 = time.monotonic()
    while not (sweep / "0" / "checkpoint.h5").exists() or _job_pid_of_run0(
            sweep, _task_pids(str(sweep))) is None:
        assert proc.poll() is None and time.monotonic() - t0 < 120, proc.communicate()
        time.sleep(0.05)
    os.kill(_job_pid_of_run0(sweep, _task_pids(str(sweep))), signal.SIGTERM)
    out, err = proc.communicate(timeout=300)
    assert proc.returncode == 2, err[-3000:]
    run0, run1 = json.loads(out)["runs"]
    assert "interrupted after" in run0["error"] and "of 400 episodes" in run0["error"]
    assert run1["episodes"] == 400
    again = subprocess.run(cmd, cwd=tmp_path, capture_output=True, text=True, timeout=300)
    assert again.returncode == 0, again.stderr[-3000:]
    assert [r["episodes"] for r in json.loads(again.stdout)["runs"]] == [400, 400]
    _assert_same_runs(sweep, basic)


FAKE_SLURM = {
    # sbatch: run every array task of the script in the background, as SLURM would; a task
    # whose job asked `scontrol requeue` while it ran is run again
    "sbatch": r"""
        script="$1"; here="$(dirname "$0")"
        jid=$(cat "$here/next_id" 2>/dev/null || echo 4242); echo $((jid + 1)) > "$here/next_id"
        cp "$script" "$here/job_$jid.sbatch"
        range=$(sed -n 's/^#SBATCH --array=\([0-9]*\)-\([0-9]*\).*/\1 \2/p' "$script")
        set -- ${range:--1 -1}
        for ((i = $1; i <= $2; i++)); do
          (
            if [ "$i" -ge 0 ]; then
              export SLURM_ARRAY_JOB_ID=$jid SLURM_ARRAY_TASK_ID=$i
              export SLURM_JOB_ID=$((jid * 100 + i + 1)); key=${jid}_$i
            else
              export SLURM_JOB_ID=$jid; key=$jid
            fi
            export SLURM_NTASKS=1 SLURM_PROCID=0 SLURM_LOCALID=0 SLURM_NODEID=0
            export SLURM_JOB_NUM_NODES=1 SLURM_JOB_NODELIST=localhost
            while :; do
              bash "$script"
              [ -e "$here/requeue_$key" ] || break
              rm -f "$here/requeue_$key"; echo "$key" >> "$here/requeued"
            done
          ) > /dev/null 2>&1 &
        done
        echo "Submitted batch job $jid"
    """,
    "srun": r"""
        out=/dev/null; err=/dev/null
        while [ $# -gt 0 ]; do
          case "$1" in
            --output) out="$2"; shift 2;;
            --error) err="$2"; shift 2;;
            --*) shift;;
            *) break;;
          esac
        done
        sub() { local s="$1"; s="${s//%A/$SLURM_ARRAY_JOB_ID}"; s="${s//%a/$SLURM_ARRAY_TASK_ID}"
                s="${s//%j/$SLURM_JOB_ID}"; echo "${s//%t/0}"; }
        out=$(sub "$out"); err=$(sub "$err"); mkdir -p "$(dirname "$out")" "$(dirname "$err")"
        exec "$@" >> "$out" 2>> "$err"
    """,
    "sacct": r"""echo "JobID|State|NodeList" """,  # no news: submitit waits for the results
    "scontrol": r"""[ "$1" = requeue ] && touch "$(dirname "$0")/requeue_$2" """,
}


@pytest.fixture
def fake_slurm(tmp_path) -> tuple[Path, dict]:
    bin_dir = tmp_path / "fake-slurm"
    bin_dir.mkdir()
    for name, body in FAKE_SLURM.items():
        (bin_dir / name).write_text("#!/bin/bash\n" + textwrap.dedent(body))
        (bin_dir / name).chmod(0o755)
    return bin_dir, dict(os.environ, PATH=f"{bin_dir}:{os.environ['PATH']}")


@needs_submitit
def test_slurm_preset_sweep_with_a_preempted_job(basic, tmp_path, fake_slurm):
    """hydra/launcher=slurm (pirl's preset) through submitit's SLURM executor, on stand-ins for
    sbatch/srun/sacct/scontrol: the sbatch script has the preset's settings, the results come
    back through the shared results file, and a preempted job is requeued by `scontrol
    requeue` and continues from its checkpoint exactly."""
    bin_dir, env = fake_slurm
    sweep, doc, logs = _preempt_sweep(tmp_path, "hydra/launcher=slurm", env=env)
    _check_requeued(sweep, doc, logs, basic)
    (script,) = bin_dir.glob("job_*.sbatch")
    text = script.read_text()
    for line in ("#SBATCH --array=0-1%2", "#SBATCH --cpus-per-task=1", "#SBATCH --mem=4GB",
                 "#SBATCH --time=240", "#SBATCH --signal=USR2@120", "#SBATCH --job-name=train",
                 "#SBATCH --open-mode=append", "export HDF5_USE_FILE_LOCKING=FALSE"):
        assert line in text, line
    assert (bin_dir / "requeued").read_text().split() == ["4242_0"]
    # the results came through a file on the "shared" filesystem, removed afterwards
    assert (tmp_path / "outputs" / ".results").is_dir()
    assert not any((tmp_path / "outputs" / ".results").iterdir())


@needs_submitit
def test_slurm_preset_matches_cpus_to_threads():
    from hydra import compose as hydra_compose
    from hydra import initialize_config_module

    with initialize_config_module("pirl_cli.conf", version_base="1.3"):
        for task, extra, cpus in [("config", [], 1), ("config", ["threads=2"], 2),
                                  ("montecarlo", ["threads=2"], 2)]:
            cfg = hydra_compose(task, ["hydra/launcher=slurm", *extra], return_hydra_config=True)
            assert cfg.hydra.launcher.cpus_per_task == cpus
            assert cfg.hydra.launcher.max_num_timeout > 0  # requeues after a time limit


# --- continuing an earlier attempt -----------------------------------------------------------
def test_continue_from_resumes_only_the_same_config(tmp_path):
    base = ("progress=false", "tau_D=0.5", "episodes=6")
    cfg = make_cfg(*base, "seed=1")
    same, ov, done = SubmititJob.continue_from(cfg, tmp_path / "run", ["seed=1"])
    assert same is cfg and ov == ["seed=1"] and done is None  # nothing there yet
    train(cfg, tmp_path / "run")
    resumed, ov, done = SubmititJob.continue_from(cfg, tmp_path / "run", ["seed=1"])
    assert resumed.resume == str(tmp_path / "run" / "checkpoint.h5") and ov == [] and done == 6
    with pytest.raises(ConfigError, match=r"this job has seed=2 \(the checkpoint: 1\) differs"):
        SubmititJob.continue_from(make_cfg(*base, "seed=2"), tmp_path / "run", ["seed=2"])
    # a job that itself resumes a run (resume=PATH episodes=9): its own checkpoint is the later
    ov = [f"resume={tmp_path / 'run' / 'checkpoint.h5'}", "episodes=9"]
    train(make_cfg(*ov), tmp_path / "longer", overrides=ov)
    resumed, _, done = SubmititJob.continue_from(make_cfg(*ov), tmp_path / "longer", ov)
    assert resumed.resume == str(tmp_path / "longer" / "checkpoint.h5") and done == 9


# --- a launcher whose extra is not installed -------------------------------------------------
BLOCK_EXTRAS = """
import importlib.abc, pkgutil, sys
BLOCKED = ("submitit", "hydra_plugins.hydra_submitit_launcher", "ray",
           "hydra_plugins.hydra_ray_launcher")
def _blocked(name):
    return any(name == b or name.startswith(b + ".") for b in BLOCKED)
class _Block(importlib.abc.MetaPathFinder):  # `import submitit` fails as if not installed
    def find_spec(self, name, path=None, target=None):
        if _blocked(name):
            raise ModuleNotFoundError(f"No module named {name!r}", name=name)
        return None
sys.meta_path.insert(0, _Block())
_walk = pkgutil.walk_packages
def walk_packages(path=None, prefix="", onerror=None):  # Hydra's plugin scan does not see it
    return (m for m in _walk(path, prefix, onerror) if not _blocked(m.name))
pkgutil.walk_packages = walk_packages
"""


@pytest.mark.parametrize("command, launcher", [
    ("train", "submitit_local"), ("train", "submitit_slurm"), ("train", "slurm"),
    ("montecarlo", "slurm"), ("train", "ray"), ("solve", "ray_cluster")])
def test_launcher_without_its_extra_is_one_line_exit_2(tmp_path, command, launcher):
    site = tmp_path / "site"
    site.mkdir()
    (site / "sitecustomize.py").write_text(BLOCK_EXTRAS)
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(site), os.environ.get(
        "PYTHONPATH", "")]).rstrip(os.pathsep))
    p = subprocess.run([sys.executable, "-m", "pirl_cli", command, "-m", "seed=0,1",
                        f"hydra/launcher={launcher}", f"hydra.sweep.dir={tmp_path / 's'}"],
                       cwd=tmp_path, capture_output=True, text=True, timeout=120, env=env)
    assert p.returncode == 2, p.stderr
    extra, needs = EXTRAS[launcher]
    assert p.stderr.strip().splitlines() == [
        f"pirl {command}: hydra/launcher={launcher} needs the {extra} extra "
        f"({needs[0][1]} is not installed): pip install 'pirl-cli[{extra}]'"]
    assert not (tmp_path / "s").exists() and not (tmp_path / "outputs").exists()


def test_missing_extra_only_for_missing_modules(monkeypatch):
    assert missing_extra("joblib") is None and missing_extra("basic") is None
    import pirl_cli.jobs.launchers as launchers

    monkeypatch.setattr(launchers, "_installed", lambda m: m != "ray")
    assert missing_extra("ray") == ("hydra/launcher=ray needs the ray extra (ray is not "
                                    "installed): pip install 'pirl-cli[ray]'")
    assert missing_extra("submitit_slurm") is None


def test_two_joblib_sweeps_in_one_process_return_every_run(tmp_path):
    """The campaigns (reproduce, systems) run several sweeps through run_task in one process;
    joblib's reused workers must report each sweep's runs to that sweep (a results file named
    in the job's config, not only inherited from the environment of the first sweep)."""
    from pirl_cli.jobs.tasks import run_task

    common = ["-m", "seed=0,1", "episodes=1", "tau=0.5", "tau_D=0.5", "progress=false",
              "hydra/launcher=joblib", "hydra.launcher.n_jobs=2"]
    first = run_task("train", [*common, f"hydra.sweep.dir={tmp_path / 'a'}"])
    second = run_task("train", [*common, f"hydra.sweep.dir={tmp_path / 'b'}"])
    assert [Path(d["run_dir"]).parent.name for d in first] == ["a", "a"]
    assert [Path(d["run_dir"]).parent.name for d in second] == ["b", "b"]
    assert all("error" not in d for d in first + second)
