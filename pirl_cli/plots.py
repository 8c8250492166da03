"""Figures: safety-probability maps (paper Fig. 1) with the drift's vector field, on any
evaluation set (:func:`plot_on_set`: a line for a 1-D grid, a heatmap for a 2-D grid or slice,
colored points for a sample).

Uses matplotlib's object API with the Agg canvas (no pyplot, no global backend switch), and
writes every file atomically: to a temporary name in the target directory, then ``os.replace``.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch

from pirl_cli.systems.base import System


def save_figure(fig, path: str | os.PathLike) -> Path:
    """Render a matplotlib ``Figure`` to ``path`` atomically (format from the suffix)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fmt = path.suffix.lstrip(".").lower() or "png"
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    FigureCanvasAgg(fig)
    try:
        fig.savefig(tmp, format=fmt, dpi=150, bbox_inches="tight")
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()
    return path


def plot_safety_map(
    path: str | os.PathLike,
    x1: Sequence[float],
    x2: Sequence[float],
    grid,
    system: System | None = None,
    title: str = "",
    vector_field: bool = True,
    arrows: int = 15,
    xlabel: str = "$x_1$",
    ylabel: str = "$x_2$",
    label: str = "safety probability",
    vmin: float = 0.0,
    vmax: float = 1.0,
    cmap: str = "viridis",
) -> Path:
    """Heatmap of a safety-probability grid, colour scale fixed to ``[0, 1]``, with a colorbar.

    ``grid[i][j]`` is the value at ``(x1[j], x2[i])`` (as :func:`pirl_cli.truth.montecarlo.to_grid`
    returns it). With a 2-D ``system`` and ``vector_field``, the drift ``f(x, 0)`` is overlaid as
    red arrows on an ``arrows x arrows`` grid (paper Fig. 1). The format follows the suffix of
    ``path`` (``.png``, ``.pdf``, ``.svg``, ...). ``xlabel``/``ylabel`` name the axes (the
    system's ``state_names``, :func:`plot_on_set`), ``label``, ``vmin``, ``vmax``, ``cmap`` the
    colour scale (an error map: ``[-1, 1]``, a diverging map). Returns the path written.
    """
    from matplotlib.figure import Figure

    x1 = np.asarray(x1, dtype=np.float64)
    x2 = np.asarray(x2, dtype=np.float64)
    g = np.asarray(grid.detach().cpu().numpy() if isinstance(grid, torch.Tensor) else grid,
                   dtype=np.float64)
    if g.shape != (len(x2), len(x1)):
        raise ValueError(f"grid has shape {g.shape}, expected [len(x2), len(x1)] = "
                         f"{(len(x2), len(x1))}")
    fig = Figure(figsize=(5.2, 4.2))
    ax = fig.add_subplot(1, 1, 1)
    mesh = ax.pcolormesh(x1, x2, g, vmin=vmin, vmax=vmax, cmap=cmap, shading="nearest")
    fig.colorbar(mesh, ax=ax, label=label)
    if system is not None and vector_field and system.state_dim == 2:
        a1 = np.linspace(x1.min(), x1.max(), arrows)
        a2 = np.linspace(x2.min(), x2.max(), arrows)
        p1, p2 = np.meshgrid(a1, a2)
        x = torch.from_numpy(np.stack([p1.ravel(), p2.ravel()], axis=1))
        u = torch.zeros(x.shape[0], system.control_dim, dtype=x.dtype)
        f = system.drift(x, u).detach().numpy()
        if np.abs(f).max() > 0:  # an identically zero field (planar's at u = 0) has no arrows
            ax.quiver(p1, p2, f[:, 0].reshape(p1.shape), f[:, 1].reshape(p1.shape),
                      color="red", angles="xy", pivot="mid", width=0.004)
    ax.set_xlim(x1.min(), x1.max())
    ax.set_ylim(x2.min(), x2.max())
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    if title:
        ax.set_title(title)
    return save_figure(fig, path)


def plot_on_set(path: str | os.PathLike, es, values, system: System | None = None,
                title: str = "", label: str = "probability", vmin: float = 0.0,
                vmax: float = 1.0, cmap: str = "viridis") -> Path | None:
    """Plot per-start ``values`` of an evaluation set; ``None`` for a grid of more than two
    varying coordinates (nothing to draw). Axes are named by the system's ``state_names``
    (issue 22 item 5); ``label``/``vmin``/``vmax``/``cmap``: the colour (or y) scale."""
    from matplotlib.figure import Figure

    v = np.asarray(values.detach().cpu().numpy() if isinstance(values, torch.Tensor)
                   else values, dtype=np.float64)
    names = system.state_names if system is not None else None
    if es.kind == "grid" and len(es.axes) == 2:
        x1, x2 = es.axes
        grid = es.reshape(v).T  # image order: [len(x2), len(x1)]
        fixed = ", ".join(f"{names[i] if names else i}={x:g}" for i, x in es.fixed.items())
        xl, yl = ((names[es.dims[0]], names[es.dims[1]]) if names
                  else (f"x{es.dims[0] + 1}", f"x{es.dims[1] + 1}"))
        path = plot_safety_map(path, x1, x2, grid, system=system if not es.fixed else None,
                               title=title + (f" ({fixed})" if fixed else ""), xlabel=xl,
                               ylabel=yl, label=label, vmin=vmin, vmax=vmax, cmap=cmap)
        return path
    fig = Figure(figsize=(5.2, 4.2))
    ax = fig.add_subplot(1, 1, 1)
    if es.kind == "grid" and len(es.axes) == 1:
        ax.plot(es.axes[0], v, lw=1.5)
        ax.set_xlabel(names[es.dims[0]] if names else f"x{es.dims[0] + 1}")
        ax.set_ylabel(label)
        pad = 0.02 * (vmax - vmin)
        ax.set_ylim(vmin - pad, vmax + pad)
    elif es.kind == "sample" and es.starts.shape[1] >= 2:
        pts = es.starts.numpy()
        sc = ax.scatter(pts[:, 0], pts[:, 1], c=v, vmin=vmin, vmax=vmax, s=6, cmap=cmap)
        fig.colorbar(sc, ax=ax, label=label)
        ax.set_xlabel(names[0] if names else "x1")
        ax.set_ylabel(names[1] if names else "x2")
    else:
        return None
    if title:
        ax.set_title(title)
    return save_figure(fig, path)
