"""Figures: safety-probability maps (paper Fig. 1) with the drift's vector field.

Uses matplotlib's object API with the Agg canvas (no pyplot, no global backend switch), and
writes every file atomically: to a temporary name in the target directory, then ``os.replace``.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch

from .systems.base import System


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
) -> Path:
    """Heatmap of a safety-probability grid, colour scale fixed to ``[0, 1]``, with a colorbar.

    ``grid[i][j]`` is the value at ``(x1[j], x2[i])`` (as :func:`pirl_cli.montecarlo.to_grid`
    returns it). With a 2-D ``system`` and ``vector_field``, the drift ``f(x, 0)`` is overlaid as
    red arrows on an ``arrows x arrows`` grid (paper Fig. 1). The format follows the suffix of
    ``path`` (``.png``, ``.pdf``, ``.svg``, ...). Returns the path written.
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
    mesh = ax.pcolormesh(x1, x2, g, vmin=0.0, vmax=1.0, cmap="viridis", shading="nearest")
    fig.colorbar(mesh, ax=ax, label="safety probability")
    if system is not None and vector_field and system.state_dim == 2:
        a1 = np.linspace(x1.min(), x1.max(), arrows)
        a2 = np.linspace(x2.min(), x2.max(), arrows)
        p1, p2 = np.meshgrid(a1, a2)
        x = torch.from_numpy(np.stack([p1.ravel(), p2.ravel()], axis=1))
        u = torch.zeros(x.shape[0], system.control_dim, dtype=x.dtype)
        f = system.drift(x, u).detach().numpy()
        ax.quiver(p1, p2, f[:, 0].reshape(p1.shape), f[:, 1].reshape(p1.shape), color="red",
                  angles="xy", pivot="mid", width=0.004)
    ax.set_xlim(x1.min(), x1.max())
    ax.set_ylim(x2.min(), x2.max())
    ax.set_xlabel("$x_1$")
    ax.set_ylabel("$x_2$")
    if title:
        ax.set_title(title)
    return save_figure(fig, path)
