"""Evaluation sets: the start states on which critics, policies and exact solutions are compared.

A system's YAML names its sets (``evaluation.sets``) and which of them ``pirl evaluate`` uses
for the critic (``evaluation.critic``: the paper's 10x10 grid on beard, where the critic is
compared with Monte Carlo of its policy) and for the policy (``evaluation.policy``: the paper's
100x100 grid, where the policy's grid mean is compared with Psi*'s). Two kinds:

- a *grid*: ``{grid: [SPEC, ...]}`` with one entry per state coordinate, either
  ``[lo, hi, n]`` (``n`` points of ``linspace(lo, hi, n)``, the coordinate varies) or a number
  (the coordinate is fixed: a slice). 1-D systems have 1-D grids; a 3-D system's 2-D slice is
  ``[[lo, hi, n], [lo, hi, n], 0.0]``;
- a *sample*: ``{sample: S, seed: 0, box: [[lo, hi], ...]}``, S states drawn uniformly from the
  box (default: ``omega_P``) with a generator seeded by ``seed`` (the same states every time).

Start states of a grid are enumerated with the *first* varying coordinate fastest (on beard:
``starts[i * len(x1) + j] = (x1[j], x2[i])``, the order Monte Carlo draws its paths in, so
numbers stay comparable across versions); :meth:`EvalSet.reshape` turns per-start values into
an array in *axis order*, ``values[i_1][i_2]... `` at ``(axes[0][i_1], axes[1][i_2], ...)``, which
is also how ``--json`` writes every grid: ``{"axes": [[...], ...], "values": nested}``.

Depends on nothing but numpy and torch (and a system's ``state_dim``, ``omega_P``).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np
import torch


@dataclass
class EvalSet:
    """A named set of start states ``starts [S, n]`` (float64)."""

    name: str
    kind: str  # "grid" or "sample"
    starts: torch.Tensor
    dims: list[int] = field(default_factory=list)  # grid: the coordinates that vary
    axes: list[np.ndarray] = field(default_factory=list)  # grid: their values
    fixed: dict[int, float] = field(default_factory=dict)  # grid: the fixed coordinates

    @property
    def shape(self) -> tuple[int, ...]:
        if self.kind == "grid":
            return tuple(len(a) for a in self.axes)
        return (int(self.starts.shape[0]),)

    @property
    def size(self) -> int:
        return int(self.starts.shape[0])

    def reshape(self, values) -> np.ndarray:
        """Per-start values ``[S]`` (or ``[..., S]``) as an axis-order array ``[..., *shape]``."""
        v = values.detach().cpu().numpy() if isinstance(values, torch.Tensor) else \
            np.asarray(values)
        if v.shape[-1] != self.size:
            raise ValueError(f"{v.shape[-1]} values for the {self.size} states of set "
                             f"{self.name!r}")
        if self.kind != "grid":
            return v
        lead = v.shape[:-1]
        g = v.reshape(*lead, *self.shape[::-1])  # first axis fastest
        nl = len(lead)
        return np.transpose(g, (*range(nl), *range(g.ndim - 1, nl - 1, -1)))

    def flat(self, grid) -> np.ndarray:
        """The inverse of :meth:`reshape`: axis-order ``[..., *shape]`` -> ``[..., S]``."""
        g = np.asarray(grid)
        if self.kind != "grid":
            return g
        nl = g.ndim - len(self.shape)
        t = np.transpose(g, (*range(nl), *range(g.ndim - 1, nl - 1, -1)))
        return t.reshape(*g.shape[:nl], self.size)

    def to_json(self, values) -> dict:
        """``{"axes": [[...], ...], "values": nested}`` (grid) or ``{"points", "values"}``."""
        v = self.reshape(values)
        if self.kind == "grid":
            return {"axes": [a.tolist() for a in self.axes], "dims": list(self.dims),
                    "fixed": {str(k): x for k, x in self.fixed.items()}, "values": v.tolist()}
        return {"points": self.starts.tolist(), "values": v.tolist()}

    def describe(self) -> dict:
        if self.kind == "grid":
            return {"name": self.name, "kind": "grid", "dims": self.dims,
                    "axes": [[float(a[0]), float(a[-1]), len(a)] for a in self.axes],
                    "fixed": self.fixed}
        return {"name": self.name, "kind": "sample", "size": self.size}


def grid_set(name: str, spec: Sequence, state_dim: int) -> EvalSet:
    """A grid from one entry per coordinate: ``[lo, hi, n]`` (varies) or a number (fixed)."""
    spec = list(spec)
    if len(spec) != state_dim:
        raise ValueError(f"evaluation set {name!r}: the grid has {len(spec)} entries, the "
                         f"state {state_dim} coordinates (one [lo, hi, n] or number each)")
    dims, axes, fixed = [], [], {}
    for i, s in enumerate(spec):
        if isinstance(s, int | float):
            fixed[i] = float(s)
            continue
        s = list(s)
        if len(s) != 3 or int(s[2]) != s[2] or s[2] < 1 or not float(s[0]) <= float(s[1]):
            raise ValueError(f"evaluation set {name!r}: coordinate {i} must be a number or "
                             f"[lo, hi, n] with lo <= hi and n >= 1, got {s!r}")
        dims.append(i)
        axes.append(np.linspace(float(s[0]), float(s[1]), int(s[2])))
    if not dims:
        raise ValueError(f"evaluation set {name!r}: a grid needs at least one varying "
                         f"coordinate")
    mesh = np.meshgrid(*axes[::-1], indexing="ij")  # last varying axis slowest
    starts = np.empty((mesh[0].size, state_dim))
    for i, v in fixed.items():
        starts[:, i] = v
    for d, m in zip(dims[::-1], mesh, strict=True):
        starts[:, d] = m.ravel()
    return EvalSet(name, "grid", torch.from_numpy(starts), dims, axes, fixed)


def sample_set(name: str, size: int, seed: int, box: Sequence[Sequence[float]]) -> EvalSet:
    """``size`` states uniform on ``box``, the same for the same ``seed``."""
    b = np.asarray(box, dtype=np.float64)
    if int(size) != size or size < 1:
        raise ValueError(f"evaluation set {name!r}: sample size must be a positive integer")
    g = torch.Generator().manual_seed(int(seed))
    u = torch.rand(int(size), b.shape[0], generator=g, dtype=torch.float64)
    lo, hi = torch.from_numpy(b[:, 0]), torch.from_numpy(b[:, 1])
    return EvalSet(name, "sample", lo + u * (hi - lo))


def build_set(name: str, spec: Mapping, state_dim: int, default_box) -> EvalSet:
    """An :class:`EvalSet` from its YAML entry (see the module docstring)."""
    if "grid" in spec:
        return grid_set(name, spec["grid"], state_dim)
    if "sample" in spec:
        box = spec.get("box") or default_box
        if len(box) != state_dim:
            raise ValueError(f"evaluation set {name!r}: box has {len(box)} sides, the state "
                             f"{state_dim} coordinates")
        return sample_set(name, spec["sample"], spec.get("seed", 0), box)
    raise ValueError(f"evaluation set {name!r} must have a 'grid' or a 'sample' entry")


def custom_grid(box: Sequence, resolution, state_dim: int) -> EvalSet:
    """``pirl montecarlo grid=custom box=... resolution=...``: ``box`` one ``[lo, hi]`` (or a
    fixed number) per coordinate, ``resolution`` one int for all varying coordinates or one
    each."""
    box = list(box)
    varying = [i for i, b in enumerate(box) if not isinstance(b, int | float)]
    res = ([int(resolution)] * len(varying) if np.ndim(resolution) == 0
           else [int(r) for r in resolution])
    if len(res) != len(varying):
        raise ValueError(f"resolution must be one int or one per varying coordinate "
                         f"({len(varying)}), got {resolution!r}")
    spec: list = []
    it = iter(res)
    for b in box:
        if isinstance(b, int | float):
            spec.append(float(b))
            continue
        if len(b) != 2 or not float(b[0]) < float(b[1]):
            raise ValueError(f"empty box: side {list(b)!r} is empty or malformed: need "
                             f"[lo, hi] with lo < hi")
        spec.append([float(b[0]), float(b[1]), next(it)])
    return grid_set("custom", spec, state_dim)


def mean_se(se) -> float:
    """Standard error of the mean of independent per-start estimates with errors ``se``."""
    se = np.asarray(se, dtype=np.float64).ravel()
    return float(np.sqrt(np.sum(se**2)) / se.size) if se.size else float("nan")
