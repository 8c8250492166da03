"""Checkpoint and metrics files of a training run (formats in :mod:`pirl_cli.storage`), and the
rules of a resume.

A checkpoint is the state tree of a run (member axis first on every array, see
:mod:`pirl_cli.learn.ensemble`), its episode records and a header. Snapshots are checkpoints whose
members were cut out of the run one by one, each when it had done exactly ``E`` episodes.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from omegaconf import DictConfig, OmegaConf

from pirl_cli.config import ConfigError, with_defaults
from pirl_cli.errors import one_line
from pirl_cli.storage import (
    CHECKPOINT_FORMAT,
    FORMAT_VERSION,
    METRIC_COLUMNS,
    METRICS_FORMAT,
    StorageError,
    atomic_h5,
    open_pirl_file,
    read_config,
    read_tree,
    stamp,
    write_metrics,
    write_tree,
)

# keys a resumed run may change; every other key must match the checkpoint's config
RESUMABLE_KEYS = {"episodes", "progress", "checkpoint_every", "threads", "resume", "device",
                  "overwrite", "logger"}


def save_checkpoint(path: Path, state: dict, records: list[list[tuple]], *, system: str,
                    seeds: list[int], config_yaml: str) -> None:
    """Write a checkpoint (atomically) from a state tree and the members' records."""
    counters = state["counters"]
    with atomic_h5(path) as f:
        stamp(f, CHECKPOINT_FORMAT, config_yaml)
        f.attrs["system"] = system
        f.attrs["num_members"] = len(seeds)
        f.attrs["global_step"] = int(np.max(np.asarray(counters["steps"])))
        f.attrs["seeds"] = np.asarray(seeds)
        write_tree(f, state)
        f.create_dataset("episodes", data=np.asarray(counters["episodes_done"]),
                         track_times=False)
        write_metrics(f.create_group("metrics"), records)


def save_metrics(path: Path, records: list[list[tuple]], *, seeds: list[int],
                 config_yaml: str) -> None:
    with atomic_h5(path) as f:
        stamp(f, METRICS_FORMAT, config_yaml)
        f.attrs["columns"] = ",".join(METRIC_COLUMNS)
        f.attrs["seeds"] = np.asarray(seeds)
        write_metrics(f, records)


def load_checkpoint(path: str | Path, members_of_run: bool = False) -> tuple[DictConfig, dict]:
    """``(config, state tree)`` of a checkpoint that can be resumed, its config merged onto the
    schema's defaults (:func:`pirl_cli.config.with_defaults`: keys added since it was saved
    take their defaults); StorageError on a bad file (a version-1 checkpoint is read for
    evaluation only, see :mod:`pirl_cli.jobs.critic`).

    Its seeds must be those of its config (``seed + k``, ``k < num_seeds``); with
    ``members_of_run`` any of them, in order (a partial snapshot: the members of a run cut out
    so far, saved under the run's config)."""
    with open_pirl_file(path, CHECKPOINT_FORMAT, (FORMAT_VERSION,)) as f:
        cfg = read_config(f)
        try:
            cfg = with_defaults(cfg)
        except Exception as exc:  # a saved value of the wrong type
            raise StorageError(f"{path}: its config does not match the schema "
                               f"({one_line(exc)})") from None
        tree = read_tree(f)
        try:
            seeds = [int(s) for s in np.asarray(f.attrs["seeds"]).ravel()]
            expect = [int(cfg.seed) + k for k in range(int(cfg.num_seeds))]
        except Exception:  # a missing attribute or a config without seed / num_seeds
            seeds, expect = None, []
    if members_of_run and seeds and seeds == sorted(set(seeds)) and set(seeds) <= set(expect):
        expect = seeds  # some of the run's members, in seed order
    if seeds != expect:
        raise StorageError(f"{path}: its seeds {seeds} do not match its config's seed and "
                           f"num_seeds {expect} (a damaged checkpoint)")
    return cfg, tree


def merge_resume(cfg: DictConfig, ckpt_cfg: DictConfig, overrides: list[str]) -> DictConfig:
    """The checkpoint's config, with the keys the user gave explicitly checked against it.

    Resumable keys (:data:`RESUMABLE_KEYS`) take the new value; any other key given on the
    command line must equal the checkpoint's, else a ConfigError names it.
    """
    merged = OmegaConf.to_container(ckpt_cfg, resolve=True)
    cur = OmegaConf.create(OmegaConf.to_container(cfg, resolve=True))
    for o in overrides:
        if "=" not in o:
            continue
        key = o.split("=", 1)[0].lstrip("+~").replace("/", ".")
        if key.startswith("hydra"):
            continue
        if key.split(".")[0] in RESUMABLE_KEYS:
            merged[key.split(".")[0]] = cur[key.split(".")[0]]
            continue
        new, old = OmegaConf.select(cur, key), OmegaConf.select(ckpt_cfg, key)
        if new != old:
            raise ConfigError(
                f"resume: {differences(key, new, old)}; a resumed run keeps its config (only "
                f"{', '.join(sorted(RESUMABLE_KEYS - {'resume'}))} may change)")
    merged["resume"] = cur["resume"]
    return OmegaConf.create(merged)


def _plain(value):
    if isinstance(value, DictConfig) or OmegaConf.is_list(value):
        return OmegaConf.to_container(value, resolve=True)
    return value


def differing_keys(key: str, new, old) -> list[tuple[str, object, object]]:
    """``[(dotted key, new, old), ...]``: the leaves where two config values differ (a group
    choice such as ``system=...`` differs in a few keys, not as a whole)."""
    new, old = _plain(new), _plain(old)
    if isinstance(new, dict) and isinstance(old, dict):
        out = []
        for k in [*new, *(k for k in old if k not in new)]:
            if new.get(k, _MISSING) != old.get(k, _MISSING):
                out += differing_keys(f"{key}.{k}", new.get(k, _MISSING), old.get(k, _MISSING))
        return out
    return [(key, new, old)]


_MISSING = type("_Missing", (), {"__repr__": lambda self: "(not set)"})()


def _short(value, limit: int = 40) -> str:
    text = repr(value)
    return text if len(text) <= limit else text[:limit - 3] + "..."


def differences(key: str, new, old, *, first: str = "given", second: str = "checkpoint's",
                most: int = 3) -> str:
    """One line naming the differing keys only: ``system.sigma=0.3 (the checkpoint's: 0.2),
    system.name='x' (...)`` (at most ``most``, then how many more)."""
    diffs = differing_keys(key, new, old)
    shown = [f"{k}={_short(a)} (the {second}: {_short(b)})" for k, a, b in diffs[:most]]
    more = f" and {len(diffs) - most} more" if len(diffs) > most else ""
    return f"{first} {', '.join(shown)}{more} differ" if len(diffs) > 1 else \
        f"{first} {shown[0]} differs" if shown else f"{first} {key} differs"
