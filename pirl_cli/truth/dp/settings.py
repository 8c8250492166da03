"""The DP's settings as a typed, frozen record (issue 21, item 3).

:func:`pirl_cli.truth.dp.solver.resolve_settings` fills a :class:`DPSettings` from a system and
the solve arguments; :meth:`DPSettings.as_dict` is its plain-data form, the one a
:class:`~pirl_cli.truth.dp.solution.DPSolution` carries as ``settings``, ``solution.h5`` stores
and :func:`~pirl_cli.truth.dp.storage.settings_key` hashes. That form is the one of before the
record existed, key for key (the optional entries only where they apply), so the cache keys of
existing solutions stay valid.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields
from typing import Any

# entries of the plain-data form that exist only where they apply (so that the settings, and
# the cache keys, of a plain box-shaped safety problem stay what they were)
OPTIONAL = ("problem", "periodic", "action_noise", "target_face", "truncation", "sharpen",
            "curved", "sets_version")


@dataclass(frozen=True)
class DPSettings:
    """Everything that determines a DP solution (docs/design.md §5, §9.1;
    :mod:`pirl_cli.truth.dp`), in the words of the mathematics.

    Attributes:
        system: ``system.describe()``, the system's parameters (its dynamics and sets).
        dt: the time step of the chain.
        n_steps: ``N``, the horizon in steps (``V_N = Psi*(N dt, .)``).
        integrator: ``"euler"`` or ``"rk4"``: how the mean ``m(x, a)`` of one step is computed.
        substeps: RK4 substeps per ``dt`` (``rk4`` only, recorded always).
        resolution: nodes per axis of the grid.
        box: the grid box ``[[lo, hi], ...]``: cut to the faces of ``C`` where it is bounded,
            ``[-pi, pi]`` on a periodic axis, at the target face for a half-space target.
        safe_box: the bounding box of ``C`` (``None`` where ``C`` is unbounded).
        scheme: ``"exact"`` (the closed-form Gaussian smoothing) or ``"gauss-hermite"``.
        scheme_version: the version of the scheme's code (a change changes the cache key).
        noise_std: exact scheme: per axis the per-step noise std ``s_i`` (``sqrt(dt) sigma``;
            the smallest level over the actions for action-dependent noise), else ``None``.
        zfactor: exact scheme: z-grid points per noise std (perhaps lowered to fit the table).
        z_grid: exact scheme: per axis ``[z0, hz, nz]`` of the grid of means on which the
            smoothed table is computed (``None`` on a noiseless axis).
        gh_order: Gauss--Hermite points per noise dimension (that scheme only).
        problem: ``"reach_avoid"`` for a reach-avoid system (absent for safety).
        periodic: the periodic axes (whole circles; absent if none).
        action_noise: action-dependent noise (exact scheme): the distinct per-axis std levels
            ``std``, each action's level ``groups`` and one z grid per level ``z_grids``.
        target_face: ``[axis, "lo" | "hi", c]`` for a half-space target ``{x_axis >= c}``
            (or ``<= c``), a grid end.
        truncation: where the unbounded side opposite a target face was cut (first-passage
            bound below ``tol``, :func:`~.solver.reach_truncation`).
        sharpen: the node values are corrected for the interpolant's smoothing bias
            (:func:`~.solver.corrects_interpolation_bias`, :func:`~.tables.sharpen`): ``True``
            along every axis, or the list of the axes it is applied along (the exact scheme's
            axes with noise, where some have none).
        curved: the representation of curved parts of ``C`` or ``T`` (dual-cell fractions,
            their subsamples and any sub-cell refinement ``refine``).
        sets_version: the version of that representation (where curved sets, a target or
            periodic axes enter).
    """

    system: dict
    dt: float
    n_steps: int
    integrator: str
    substeps: int
    resolution: list[int]
    box: list[list[float]]
    safe_box: list[list[float | None]]
    scheme: str
    scheme_version: int
    noise_std: list[float] | None
    zfactor: float | None
    z_grid: list | None
    gh_order: int | None
    problem: str | None = None
    periodic: list[int] | None = None
    action_noise: dict | None = None
    target_face: list | tuple | None = None
    truncation: dict | None = None
    sharpen: bool | list[int] | None = None
    curved: dict | None = None
    sets_version: int | None = None

    @property
    def periodic_axes(self) -> list[bool]:
        """Per axis: whether it is periodic."""
        per = set(self.periodic or ())
        return [i in per for i in range(len(self.resolution))]

    @property
    def spacing(self) -> list[float]:
        """The grid spacing ``h_i`` per axis (``2 pi / K`` on a periodic axis)."""
        return [(hi - lo) / (r if per else r - 1) for (lo, hi), r, per
                in zip(self.box, self.resolution, self.periodic_axes, strict=True)]

    def as_dict(self) -> dict[str, Any]:
        """The plain-data form (what :class:`DPSolution` carries and the cache key hashes):
        every entry, the optional ones only where they are set."""
        out = {}
        for f in fields(self):
            v = getattr(self, f.name)
            if f.name in OPTIONAL and not v:
                continue
            out[f.name] = v
        return out

    @classmethod
    def from_dict(cls, settings: dict) -> DPSettings:
        """The record of a plain-data form (a loaded solution's ``settings``); entries that are
        not settings (``solve_seconds``) are left out."""
        names = {f.name for f in fields(cls)}
        return cls(**{k: v for k, v in settings.items() if k in names})


def finite_or_none(v: float) -> float | None:
    """``v``, or ``None`` for an infinite bound (the plain-data form of an unbounded side)."""
    return v if math.isfinite(v) else None
