"""``pirl merge CKPT CKPT ... out=DIR``: one ensemble checkpoint from runs of consecutive seeds.

Member ``k`` of ``num_seeds=K, seed=s`` is the run ``num_seeds=1, seed=s+k`` bit for bit
(:mod:`pirl_cli.learn.ensemble`; ``tests/test_ensemble.py``), so an ensemble trained as several
runs side by side -- one per core, one per cluster job -- is the ensemble of the one run with
``seed = `` the smallest seed and ``num_seeds = `` their sum. :func:`merge_checkpoints` writes
the checkpoint that run would have written: every array of the state tree (member axis first,
:mod:`pirl_cli.storage`) joined on the member axis in seed order, the members' episode records,
and the first run's config with ``seed`` and ``num_seeds`` set (``tests/test_merge.py`` pins
it, array for array and record for record, against a run trained as one). It evaluates, plots,
exports and resumes as that run's.

What may differ between the inputs: ``seed``, ``num_seeds`` and the keys a resume may change
(:data:`pirl_cli.jobs.checkpoint.RESUMABLE_KEYS`: the episode budget, progress, threads, ...);
the members may have done different numbers of episodes (runs in progress), which the result
reports. Anything else is refused in one line: a config key that differs, seeds that overlap or
leave a gap (a config holds ``seed`` and ``num_seeds`` only), an output directory that holds a
run (``overwrite=true`` replaces it; never an input's own directory).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from omegaconf import OmegaConf

from pirl_cli.errors import ConfigError, one_line
from pirl_cli.jobs.checkpoint import (
    RESUMABLE_KEYS,
    differences,
    load_checkpoint,
    save_checkpoint,
    save_metrics,
)
from pirl_cli.jobs.rundir import result_files
from pirl_cli.learn.ensemble import stack_members
from pirl_cli.storage import arrays_to_records

SEED_KEYS = {"seed", "num_seeds"}
SETTINGS = ("out", "overwrite")


class _Run:
    """One input: its path, its config as saved (not merged onto the schema's defaults, so the
    merged config is the one a run of all members would have saved), its state and records."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        self.cfg, tree = load_checkpoint(self.path)  # StorageError (one line) on a bad file
        # the root's attributes are in the tree as strings: the config as saved, the system
        self.saved_cfg = OmegaConf.create(tree["config"])
        self.system = tree["system"]
        self.seed, self.num_seeds = int(self.cfg.seed), int(self.cfg.num_seeds)
        metrics = tree.pop("metrics")
        tree.pop("episodes")
        self.state = {k: v for k, v in tree.items() if not isinstance(v, str)}
        self.records = arrays_to_records({**metrics["episodes"], "counts": metrics["counts"]})
        self.episodes = [int(e) for e in np.asarray(self.state["counters"]["episodes_done"])]

    @property
    def seeds(self) -> str:
        last = self.seed + self.num_seeds - 1
        return f"{self.seed}" if last == self.seed else f"{self.seed}-{last}"

    def run_keys(self) -> dict:
        c = OmegaConf.to_container(self.cfg, resolve=True)
        return {k: v for k, v in c.items() if k not in RESUMABLE_KEYS | SEED_KEYS}


def _check_compatible(runs: list[_Run]) -> None:
    """One config but for the seeds, and seeds that follow each other (runs sorted by seed)."""
    first = runs[0]
    base = first.run_keys()
    for r in runs[1:]:
        keys = r.run_keys()
        if keys != base:
            k = next(k for k in [*base, *keys] if keys.get(k) != base.get(k))
            raise ConfigError(
                f"{r.path} is not a run of {first.path}'s config: "
                f"{differences(k, keys.get(k), base.get(k), first='its', second='other run')}"
                f" (only seed, num_seeds and {', '.join(sorted(RESUMABLE_KEYS))} may differ)")
    for a, b in zip(runs, runs[1:], strict=False):
        end = a.seed + a.num_seeds
        if b.seed < end:
            raise ConfigError(f"{a.path} (seeds {a.seeds}) and {b.path} (seeds {b.seeds}) "
                              f"overlap: each member may be merged once")
        if b.seed > end:
            gap = f"{end}" if b.seed == end + 1 else f"{end}-{b.seed - 1}"
            raise ConfigError(f"seeds {gap} are missing between {a.path} (seeds {a.seeds}) and "
                              f"{b.path} (seeds {b.seeds}): a merged run holds consecutive "
                              f"seeds (train them, or merge the runs on either side apart)")


def _join(trees: list[dict]) -> dict:
    """The state trees joined on the member axis (:func:`pirl_cli.learn.ensemble.
    stack_members`); trees that do not fit together are a one-line ConfigError."""
    try:
        return stack_members(trees)
    except (KeyError, RuntimeError, TypeError) as exc:  # a missing array, another shape
        raise ConfigError(f"the checkpoints' states do not fit together ({one_line(exc)}): "
                          f"not runs of one config and pirl version") from None


def merge_checkpoints(checkpoints: list[str], out: str | None = None,
                      overwrite: bool = False) -> dict:
    """Write ``out/checkpoint.h5`` and ``out/metrics.h5``, the ensemble of the runs of
    ``checkpoints`` (see the module docstring); returns what was written."""
    if len(checkpoints) < 2:
        raise ConfigError("merge needs two or more checkpoints: pirl merge CKPT CKPT ... "
                          "out=DIR")
    if not out:
        raise ConfigError("merge needs out=DIR, the directory of the merged run")
    runs = sorted((_Run(p) for p in checkpoints), key=lambda r: r.seed)
    _check_compatible(runs)
    out_dir = Path(out)
    if out_dir.exists() and not out_dir.is_dir():
        raise ConfigError(f"out={out} is a file; give a directory")
    if out_dir.is_dir():
        inputs = {r.path.resolve().parent for r in runs}
        if out_dir.resolve() in inputs:
            raise ConfigError(f"out={out} is an input's own run directory; give a new one")
        found = result_files(out_dir)
        if found and not overwrite:
            raise ConfigError(f"out={out} holds a run's files ({found[0].name}, ...); choose "
                              f"another directory or replace them with overwrite=true")
        for p in found:
            p.unlink(missing_ok=True)
    state = _join([r.state for r in runs])
    records = [rec for r in runs for rec in r.records]
    first = runs[0]
    cfg = OmegaConf.to_container(first.saved_cfg, resolve=True)
    K = sum(r.num_seeds for r in runs)
    cfg["seed"], cfg["num_seeds"] = first.seed, K
    config_yaml = OmegaConf.to_yaml(OmegaConf.create(cfg))
    seeds = list(range(first.seed, first.seed + K))
    out_dir.mkdir(parents=True, exist_ok=True)
    ckpt, metrics = out_dir / "checkpoint.h5", out_dir / "metrics.h5"
    save_checkpoint(ckpt, state, records, system=first.system, seeds=seeds,
                    config_yaml=config_yaml)
    save_metrics(metrics, records, seeds=seeds, config_yaml=config_yaml)
    episodes = [e for r in runs for e in r.episodes]
    return {"checkpoint": str(ckpt), "metrics": str(metrics), "system": first.system,
            "members": K, "seeds": seeds, "episodes": episodes,
            "inputs": [{"checkpoint": str(r.path), "seeds": r.seeds} for r in runs]}


def parse_settings(args: list[str]) -> tuple[list[str], dict]:
    """``CKPT ... out=DIR [overwrite=true]`` -> the checkpoints and the keyword arguments of
    :func:`merge_checkpoints`; an unknown ``key=value`` is a ConfigError naming it."""
    paths, kw = [], {}
    for a in args:
        if "=" not in a:
            paths.append(a)
            continue
        key, val = a.split("=", 1)
        if key not in SETTINGS:
            raise ConfigError(f"unknown setting {key!r}; allowed: {', '.join(SETTINGS)}")
        if key == "overwrite":
            if val.lower() not in ("true", "false"):
                raise ConfigError(f"overwrite={val}: give true or false")
            kw[key] = val.lower() == "true"
        else:
            kw[key] = val
    return paths, kw


def print_merge(result: dict) -> None:
    """What was joined and where it went, one line each."""
    ins = ", ".join(f"{i['checkpoint']} ({i['seeds']})" for i in result["inputs"])
    eps = result["episodes"]
    span = f"{min(eps)}" if min(eps) == max(eps) else f"{min(eps)}-{max(eps)}"
    print(f"pirl merge: {result['members']} members of {result['system']} (seeds "
          f"{result['seeds'][0]}-{result['seeds'][-1]}, {span} episodes each) -> "
          f"{result['checkpoint']}")
    print(f"  from {ins}")
