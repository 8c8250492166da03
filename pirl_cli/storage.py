"""HDF5 files of pirl: atomic writes and the checkpoint / metrics formats.

Every file is written to a temporary name in the target directory, flushed and fsynced, then
renamed over the target (``os.replace`` is atomic on POSIX), so a crash at any moment leaves
either the previous file or the new one, never a half-written one.

Checkpoint (``checkpoint.h5``), format ``pirl-checkpoint`` version :data:`FORMAT_VERSION`:

- attrs: ``format``, ``format_version``, ``pirl_version``, ``config`` (resolved config, YAML),
  ``system`` (name), ``num_members``, ``global_step``, ``seeds``;
- ``weights/layer{i}/W [K, in, out]``, ``weights/layer{i}/b [K, out]`` -- member axis first;
- ``target/theta [K, P]`` (target network, flat), ``optim/{m,v,t}`` (Adam moments, step counts);
- ``replay/*``, ``rng/*`` (generators, chunks, one position per member), ``env/*``,
  ``counters/*``: the rest of the training state, member axis first on every dataset, so that a
  resumed run continues exactly and one member can be cut out (see :mod:`pirl_cli.learn.ensemble`);
- ``episodes [K]``: episodes completed per member;
- ``metrics/``: every member's episode records, laid out as in ``metrics.h5``.

Metrics (``metrics.h5``): group ``episodes`` with one dataset per column, each ``[K, E]``
(member, episode): ``return``, ``safe``, ``length``, ``epsilon``, ``loss_data``, ``loss_pde``,
``loss_boundary``, ``loss_bellman`` (the chain's Bellman term, raw; 0 without it), ``loss_total``
(weighted), ``updates``; ``counts [K]``, the number of records
of each member. Members of a run in progress (a periodic checkpoint) can have done different
numbers of episodes: ``E = max(counts)`` and member ``k``'s row is valid up to ``counts[k]``,
padded after it (NaN in float columns, -1 in ``length`` and ``updates``); a finished run has
``counts = [episodes] * K`` and no padding. attrs ``columns``, ``config``, ``seeds``.
A column added after a file was written (:data:`ADDED_COLUMNS`: ``loss_bellman``, issue 20) is
read from an older file as NaN (not recorded), by :func:`read_metrics` and
:func:`arrays_to_records` (compare, plot and resume of such a file work as before).

Version 2 added the per-member stream positions, ``counters/steps`` and ``counts``. Version 1
files are still read for evaluation (their weights are unchanged) but cannot be resumed.
"""

from __future__ import annotations

import contextlib
import os
import tempfile
from collections.abc import Iterator
from pathlib import Path

import h5py
import numpy as np

from pirl_cli import __version__
from pirl_cli.errors import StorageError

FORMAT_VERSION = 2
READABLE_VERSIONS = (1, 2)  # versions whose weights and metrics are read (1: not resumable)
CHECKPOINT_FORMAT = "pirl-checkpoint"
METRICS_FORMAT = "pirl-metrics"
METRIC_COLUMNS = ("return", "safe", "length", "epsilon", "loss_data", "loss_pde",
                  "loss_boundary", "loss_bellman", "loss_total", "updates")
# columns added after metrics files were first written: an older file without one reads NaN
ADDED_COLUMNS = ("loss_bellman",)
INT_COLUMNS = ("length", "updates")


def _temp_beside(path: Path) -> str:
    """A new empty temporary file in ``path``'s directory, with umask-respecting permissions."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(tmp, 0o666 & ~umask)
    return tmp


@contextlib.contextmanager
def atomic_h5(path: str | os.PathLike) -> Iterator[h5py.File]:
    """Open a temporary HDF5 file beside ``path``; on success fsync and rename it to ``path``.

    On any exception the temporary file is removed and ``path`` is left untouched.
    """
    path = Path(path)
    tmp = _temp_beside(path)
    try:
        with h5py.File(tmp, "w", track_order=True) as f:
            yield f
        with open(tmp, "rb+") as fh:
            os.fsync(fh.fileno())
        os.replace(tmp, path)
        with contextlib.suppress(OSError):  # make the rename durable
            dfd = os.open(path.parent, os.O_RDONLY)
            try:
                os.fsync(dfd)
            finally:
                os.close(dfd)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> None:
    """Write ``data`` to ``path`` atomically (temporary file + fsync + rename)."""
    path = Path(path)
    tmp = _temp_beside(path)
    try:
        with open(tmp, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise


def write_tree(group: h5py.Group, tree: dict) -> None:
    """Write a nested dict of arrays / scalars / strings into ``group`` (strings as attrs)."""
    for key, val in tree.items():
        if isinstance(val, dict):
            write_tree(group.create_group(key), val)
        elif isinstance(val, str):
            group.attrs[key] = val
        else:
            group.create_dataset(key, data=np.asarray(val), track_times=False)


def read_tree(group: h5py.Group) -> dict:
    """Inverse of :func:`write_tree`."""
    out: dict = {k: str(v) for k, v in group.attrs.items()}
    for key, item in group.items():
        out[key] = read_tree(item) if isinstance(item, h5py.Group) else item[()]
    return out


def open_pirl_file(path: str | os.PathLike, expected_format: str,
                   versions: tuple[int, ...] = (FORMAT_VERSION,)) -> h5py.File:
    """Open ``path`` read-only and check that it is a pirl file of the expected format and one
    of ``versions``.

    Raises :class:`StorageError` with a one-line message otherwise.
    """
    p = Path(path)
    if not p.exists():
        raise StorageError(f"{p}: no such file; pass the path of a {expected_format} .h5 file")
    if p.is_dir():
        raise StorageError(f"{p} is a directory; pass the {expected_format} .h5 file inside it")
    if not h5py.is_hdf5(p):
        raise StorageError(f"{p} is not an HDF5 file (corrupt or not written by pirl)")
    try:
        f = h5py.File(p, "r")
    except OSError as exc:
        raise StorageError(f"{p}: cannot open as HDF5 ({exc.__class__.__name__})") from None
    fmt = f.attrs.get("format")
    if fmt is None or str(fmt) != expected_format:
        f.close()
        raise StorageError(
            f"{p} is an HDF5 file but not a {expected_format} (format attribute: {fmt!r})"
        )
    try:
        ver = int(f.attrs.get("format_version", -1))
    except (TypeError, ValueError):
        ver = -1
    if ver not in versions:
        f.close()
        allowed = " or ".join(map(str, versions))
        hint = ("; a version-1 checkpoint can be evaluated but not resumed (retrain it)"
                if ver in READABLE_VERSIONS else "")
        raise StorageError(f"{p} has {expected_format} format version {ver}; this pirl "
                           f"({__version__}) reads version {allowed} here{hint}")
    return f


def read_config(f: h5py.File):
    """The ``config`` attribute of a pirl file as an OmegaConf config; StorageError if it is
    missing or not a YAML mapping."""
    from omegaconf import DictConfig, OmegaConf

    text = f.attrs.get("config")
    if text is None:
        raise StorageError(f"{f.filename}: has no config attribute (not a complete pirl file)")
    try:
        cfg = OmegaConf.create(str(text))
    except Exception as exc:  # yaml and omegaconf errors
        raise StorageError(f"{f.filename}: its config attribute is not valid YAML "
                           f"({exc.__class__.__name__})") from None
    if not isinstance(cfg, DictConfig):
        raise StorageError(f"{f.filename}: its config attribute is not a mapping")
    return cfg


def stamp(f: h5py.File, fmt: str, config_yaml: str) -> None:
    """Write the common header attributes."""
    f.attrs["format"] = fmt
    f.attrs["format_version"] = FORMAT_VERSION
    f.attrs["pirl_version"] = __version__
    f.attrs["config"] = config_yaml


# --- episode records ------------------------------------------------------------------------
_LEGACY_COLUMNS = tuple(c for c in METRIC_COLUMNS if c not in ADDED_COLUMNS)


def _full_record(r: tuple) -> tuple:
    """A record in :data:`METRIC_COLUMNS` order; one in the order from before
    :data:`ADDED_COLUMNS` (shorter by them) gets NaN there."""
    if len(r) != len(_LEGACY_COLUMNS) or len(r) == len(METRIC_COLUMNS):
        return r
    named = dict(zip(_LEGACY_COLUMNS, r, strict=True))
    return tuple(named.get(c, np.nan) for c in METRIC_COLUMNS)


def records_to_arrays(records: list[list[tuple]]) -> dict[str, np.ndarray]:
    """Per-member records (tuples in :data:`METRIC_COLUMNS` order, or in the order from before
    :data:`ADDED_COLUMNS`: NaN there) as ``[K, max E]`` arrays padded after each member's last
    record, plus ``counts [K]`` (see the module docstring)."""
    counts = np.array([len(r) for r in records], dtype=np.int64)
    E = int(counts.max()) if counts.size else 0
    records = [[_full_record(r) for r in rec] for rec in records]
    out: dict[str, np.ndarray] = {}
    for j, col in enumerate(METRIC_COLUMNS):
        if col in INT_COLUMNS:
            a = np.full((len(records), E), -1, dtype=np.int64)
        else:
            a = np.full((len(records), E), np.nan, dtype=np.float64)
        for k, rec in enumerate(records):
            if rec:
                a[k, :len(rec)] = [r[j] for r in rec]
        out[col] = a
    out["counts"] = counts
    return out


def arrays_to_records(arrays: dict) -> list[list[tuple]]:
    """The inverse of :func:`records_to_arrays` (``counts`` absent: every row is full; a column
    of :data:`ADDED_COLUMNS` absent: NaN, an older file's)."""
    arrays = with_added_columns(arrays)
    cols = [np.asarray(arrays[c]) for c in METRIC_COLUMNS]
    K, E = cols[0].shape
    for c, a in zip(METRIC_COLUMNS, cols, strict=True):
        if a.shape != (K, E):
            raise ValueError(f"metrics column {c} has shape {a.shape}, the others {(K, E)}")
    counts = np.asarray(arrays["counts"]) if "counts" in arrays else np.full(K, E)
    if counts.shape != (K,) or (counts < 0).any() or (counts > E).any():
        raise ValueError(f"metrics counts {counts.tolist()} do not fit tables of shape {(K, E)}")
    return [[tuple(c[k, e].item() for c in cols) for e in range(int(counts[k]))]
            for k in range(K)]


def with_added_columns(tables: dict) -> dict:
    """``tables`` with every column of :data:`ADDED_COLUMNS` it lacks filled with NaN (the
    shape of its ``return`` column): a file written before the column existed."""
    missing = [c for c in ADDED_COLUMNS if c not in tables]
    if not missing or "return" not in tables:
        return tables
    shape = np.asarray(tables["return"]).shape
    return {**tables, **{c: np.full(shape, np.nan, dtype=np.float64) for c in missing}}


def write_metrics(group: h5py.Group, records: list[list[tuple]]) -> None:
    """``group/episodes/<column> [K, E]`` and ``group/counts [K]``."""
    arrays = records_to_arrays(records)
    counts = arrays.pop("counts")
    write_tree(group.create_group("episodes"), arrays)
    group.create_dataset("counts", data=counts, track_times=False)


def read_metrics(path: str | os.PathLike) -> tuple[dict[str, np.ndarray], np.ndarray]:
    """``(tables, counts)`` of a ``metrics.h5``: ``tables[column] [K, E]`` and the number of
    valid records of each member ``counts [K]`` (all ``E`` in a version-1 file)."""
    with open_pirl_file(path, METRICS_FORMAT, READABLE_VERSIONS) as f:
        try:
            tables = {c: f["episodes"][c][()] for c in f["episodes"]}
            K, E = tables["return"].shape
            counts = f["counts"][()] if "counts" in f else np.full(K, E, dtype=np.int64)
        except (KeyError, ValueError) as exc:
            raise StorageError(f"{path}: metrics file is incomplete ({exc})") from None
    return with_added_columns(tables), np.asarray(counts, dtype=np.int64)


def common_episodes(tables: dict[str, np.ndarray], counts: np.ndarray) -> dict[str, np.ndarray]:
    """The tables cut to the episodes every member has done (``min(counts)`` columns)."""
    E = int(counts.min()) if counts.size else 0
    return {c: v[:, :E] for c, v in tables.items()}
