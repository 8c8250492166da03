"""DP solutions on disk: HDF5 files and the cache keyed by the settings."""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Callable
from pathlib import Path

import numpy as np

from pirl_cli.truth.dp.solution import DPSolution
from pirl_cli.truth.dp.solver import solve


def settings_key(settings: dict) -> str:
    """Hash of everything that determines a solution (system, N, integrator, grid, scheme)."""
    keep = {k: v for k, v in settings.items() if k != "solve_seconds"}
    blob = json.dumps(keep, sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(blob.encode()).hexdigest()[:20]


def save_solution(path: str | os.PathLike, sol: DPSolution) -> Path:
    """Write ``sol`` to HDF5 atomically (a unique temporary file, fsync, ``os.replace``), so
    that processes solving the same settings at once cannot corrupt a shared cache file."""
    from pirl_cli.storage import atomic_h5

    path = Path(path)
    with atomic_h5(path) as f:
        f.attrs["settings"] = json.dumps(sol.settings, sort_keys=True)
        f.attrs["format"] = "pirl-dp-solution"
        f.attrs["doc"] = ("V[n]: node values of the continuation value g_n, n = 0..N, whose "
                          "interpolant gives V_n = 1[T] + 1[C minus T] I[g_n] (limit from inside "
                          "C on nodes on dC, from outside T on a target face); greedy[n-1]: "
                          "greedy action index (a row of actions) with n steps to go; actions: "
                          "the controls maximised over [A, m] (settings.system.control_grid "
                          "when they are a grid over the control box); axis_i: grid nodes")
        f.create_dataset("V", data=sol.V, compression="gzip", track_times=False)
        f.create_dataset("greedy", data=sol.greedy, compression="gzip", track_times=False)
        for i, a in enumerate(sol.axes):
            f.create_dataset(f"axis_{i}", data=np.asarray(a), track_times=False)
        if sol.system is not None:
            f.create_dataset("actions", data=sol.system.actions.double().numpy(),
                             track_times=False)
    return path


def load_solution(path: str | os.PathLike, system=None) -> DPSolution:
    """Read a solution written by :func:`save_solution`; pass ``system`` for q_values/policy
    (and for values of a system with curved sets)."""
    import h5py

    with h5py.File(path, "r") as f:
        settings = json.loads(f.attrs["settings"])
        V = f["V"][...]
        greedy = f["greedy"][...]
        axes = []
        i = 0
        while f"axis_{i}" in f:
            axes.append(f[f"axis_{i}"][...])
            i += 1
    if system is not None and json.loads(json.dumps(system.describe())) != settings["system"]:
        raise ValueError(f"{path}: the solution was computed for system {settings['system']}, "
                         f"not {system.describe()}")
    return DPSolution(axes=axes, V=V, greedy=greedy, settings=settings, system=system)


def cache_path(system, n_steps: int, cache_dir: str | os.PathLike, **settings
               ) -> tuple[Path, str]:
    """``(file, key)`` of the cached solution of these settings in ``cache_dir`` (the file
    need not exist): :func:`settings_key` of the resolved settings."""
    from pirl_cli.truth.dp import solver

    st = solver.resolve(system, n_steps, settings.get("integrator", "euler"),
                        settings.get("resolution"), settings.get("box"),
                        settings.get("scheme", "auto"), settings.get("substeps", 10),
                        settings.get("zfactor", 8.0), settings.get("gh_order", 16),
                        settings.get("max_z"))
    key = settings_key(st)
    return Path(cache_dir) / f"dp-{system.name}-N{int(n_steps)}-{key}.h5", key


def solve_cached(system, n_steps: int, *, cache_dir: str | os.PathLike,
                 progress: Callable[[int, int], None] | None = None, **settings) -> DPSolution:
    """:func:`pirl_cli.truth.dp.solve` with an HDF5 cache in ``cache_dir`` keyed by
    :func:`settings_key`.

    The key covers ``system.describe()`` (so a system must describe every parameter that
    changes its dynamics or its sets), ``n_steps``, the integrator, grid, scheme and versions.
    """
    path, key = cache_path(system, n_steps, cache_dir, **settings)
    if path.exists():
        try:
            sol = load_solution(path, system)
            if settings_key(sol.settings) == key:
                return sol
        except (OSError, KeyError, ValueError):
            pass  # unreadable or stale: recompute and overwrite
    sol = solve(system, n_steps, progress=progress, **settings)
    save_solution(path, sol)
    return sol


def values_cached(system, n_steps: int, sets: dict, *, cache_dir: str | os.PathLike,
                  progress: Callable[[int, int], None] | None = None,
                  **settings) -> tuple[dict[str, np.ndarray], DPSolution | None]:
    """``V_N`` at the start states of named sets, ``{name: starts [S, n]}``, from the value
    cache beside the cached solution (``<solution>.values.h5``: per set its starts and
    values), without reading the solution where every set is there with the same starts;
    otherwise the solution (:func:`solve_cached`) computes the missing ones and the cache
    is rewritten. Returns ``(values [S] float64 per name, the solution or None where it was
    not needed)``.

    Why: reading a 3-D solution (every ``V_n`` of 2M nodes, 0.34 GB on dubins) and the first
    interpolation on it took 7 s of each dubins evaluation; the values of the same sets are all
    an evaluation reads from it.
    """
    import h5py
    import torch

    from pirl_cli.storage import atomic_h5

    path, key = cache_path(system, n_steps, cache_dir, **settings)
    side = path.with_suffix(".values.h5")
    have: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    if side.exists() and path.exists():
        try:
            with h5py.File(side, "r") as f:
                if f.attrs.get("key") == key:
                    have = {n: (g["starts"][()], g["value"][()]) for n, g in f.items()}
        except (OSError, KeyError, ValueError):
            have = {}  # unreadable: recomputed and rewritten
    out, sol = {}, None
    for name, starts in sets.items():
        st = np.asarray(torch.as_tensor(starts, dtype=torch.float64))
        if name in have and have[name][0].shape == st.shape and np.array_equal(have[name][0], st):
            out[name] = have[name][1]
            continue
        if sol is None:
            sol = solve_cached(system, n_steps, cache_dir=cache_dir, progress=progress,
                               **settings)
        out[name] = sol.value(n_steps, torch.as_tensor(st)).double().numpy()
        have[name] = (st, out[name])
    if sol is not None:
        with atomic_h5(side) as f:
            f.attrs["key"] = key
            for name, (st, v) in have.items():
                g = f.create_group(name)
                g.create_dataset("starts", data=st, track_times=False)
                g.create_dataset("value", data=v, track_times=False)
    return out, sol
