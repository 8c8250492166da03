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
