"""A system with its finite action set replaced by a grid over its control box (``pirl solve
control_levels=L``): the ground truth for continuous controls up to that grid.

The DP maximises over ``system.actions``; :func:`with_control_grid` returns a copy of the system
whose ``actions`` are ``L`` values per input over ``system.control_box`` (``linspace(lo, hi,
L)``, the cartesian product for ``m`` inputs: ``L^m`` controls) and whose ``describe()`` records
the grid (``control_grid``), so the DP's cache key, ``solution.h5`` and a loaded solution's
system check all tell the solutions apart. Nothing of the system's class is edited: the copy is
an instance of a subclass created once per system class (:func:`_grid_class`) that overrides
``describe`` only, so every method of the system (drift, diffusion, sets, the nominal
controller) is its own, and base-class code that reads ``actions`` (the DP, the greedy policy,
Monte Carlo's random policy) sees the grid. Grids with ``2 L - 1`` levels nest the grid of
``L`` (every second value), which is how the convergence report refines it.
"""

from __future__ import annotations

import copy

import torch

from pirl_cli.systems.base import grid_values

MAX_CONTROLS = 4096  # L^m: the DP's work and memory grow linearly with the number of controls

_CLASSES: dict[type, type] = {}


def control_values(system, levels: int) -> list[torch.Tensor]:
    """Per input: ``linspace(lo, hi, levels)`` over ``system.control_box``, float64
    (:func:`pirl_cli.systems.base.grid_values`: exactly symmetric with an exact 0 for odd
    ``levels``, the grid of ``2 L - 1`` levels nesting that of ``L`` bit for bit)."""
    return [grid_values(lo, hi, levels) for lo, hi in system.control_box.tolist()]


def control_grid(system, levels: int) -> torch.Tensor:
    """The grid of :func:`control_values`: ``[L^m, m]`` (the first input varying slowest)."""
    vals = control_values(system, levels)
    return torch.cartesian_prod(*vals).reshape(-1, len(vals)).to(torch.float64)


def check_levels(levels, system=None) -> int:
    """``levels`` as an int >= 2 (and at most :data:`MAX_CONTROLS` controls on ``system``), or
    a one-line :class:`ValueError` naming the setting."""
    if isinstance(levels, bool) or not isinstance(levels, int) or levels < 2:
        raise ValueError(f"control_levels={levels!r} is invalid: need an integer >= 2 (values "
                         f"per control input over system.control_box), or null for the "
                         f"system's actions")
    if system is not None:
        count = int(control_grid(system, levels).shape[0])
        if count > MAX_CONTROLS:
            raise ValueError(f"control_levels={levels} gives {count} controls on system "
                             f"{system.name!r} ({system.control_dim} inputs); at most "
                             f"{MAX_CONTROLS}: use fewer levels")
    return int(levels)


def _grid_class(cls: type) -> type:
    """The subclass of ``cls`` whose ``describe()`` adds ``control_grid`` (one per class)."""
    if getattr(cls, "_control_grid_class", False):
        return cls
    if cls not in _CLASSES:
        def describe(self) -> dict:
            d = super(sub, self).describe()
            d["control_grid"] = {"levels": self.control_levels,
                                 "box": self.control_box.tolist(),
                                 "count": int(self.actions.shape[0])}
            return d

        def __reduce__(self):  # picklable: rebuilt from the original system
            return with_control_grid, (self._control_base, self.control_levels)

        sub = type(cls.__name__ + "ControlGrid", (cls,),
                   {"describe": describe, "__reduce__": __reduce__,
                    "_control_grid_class": True, "__module__": __name__,
                    "__doc__": f"{cls.__name__} with its actions a grid over its control box "
                               f"(pirl_cli.truth.dp.controls.with_control_grid)."})
        _CLASSES[cls] = sub
    return _CLASSES[cls]


def with_control_grid(system, levels: int | None):
    """``system`` with ``actions`` the grid of ``levels`` values per input over its control box
    (``None``: ``system`` itself). The system is not modified; a system that already has a
    control grid is re-gridded from the original."""
    if levels is None:
        return system
    base = getattr(system, "_control_base", system)
    levels = check_levels(levels, base)
    out = copy.copy(base)
    out.__class__ = _grid_class(type(base))
    out._control_base = base
    out.control_levels = levels
    out.actions = control_grid(base, levels)
    return out


def controls_of(system) -> dict:
    """What a result records about the controls the DP maximised over: ``levels`` (``None``:
    the system's own action set), ``count`` and, for a grid, the box and per-input values."""
    levels = getattr(system, "control_levels", None)
    out = {"levels": levels, "count": int(system.actions.shape[0]),
           "box": system.control_box.tolist()}
    if levels is not None:
        out["values"] = [v.tolist() for v in control_values(system, levels)]
    else:
        out["actions"] = system.actions.squeeze(-1).tolist() if system.control_dim == 1 \
            else system.actions.tolist()
    return out
