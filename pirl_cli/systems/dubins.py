"""``dubins`` / ``dubins_reach``: a noisy unicycle at constant speed (3-D, psi periodic).

State ``x = [px, py, psi]``::

    d px  = v cos(psi) dt + s_x dW_1
    d py  = v sin(psi) dt + s_y dW_2
    d psi = omega dt      + s_psi dW_3,      omega from a finite set of turn rates

``psi`` is periodic (wrapped into ``[-pi, pi)``). The safe set is the open box
``|px|, |py| < L`` minus the closed obstacle disc ``|p - c_obs| <= r_obs``; its signed distance
is ``min(L - |px|, L - |py|, |p - c_obs| - r_obs)`` (exact inside the box and outside the
disc, sign-correct everywhere). With ``problem: reach_avoid`` (``dubins_reach``) the target is
the closed goal disc ``|p - c_goal| <= r_goal`` (``target_distance = r_goal - |p - c_goal|``),
which must lie inside ``C``.

Boundary points are placed exactly on the zero level sets (:meth:`Dubins.lateral_points`,
:meth:`Dubins.target_points`) from the caller's uniforms only. Parameters and measurements:
docs/systems/SYSTEMS.md.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

import torch

from pirl_cli.systems.arena import Arena
from pirl_cli.systems.base import System
from pirl_cli.systems.interval import _floats

_SLICES = {
    "slice_psi0": {"grid": [[-2.0, 2.0, 21], [-2.0, 2.0, 21], 0.0]},
    "slice_psi90": {"grid": [[-2.0, 2.0, 21], [-2.0, 2.0, 21], math.pi / 2]},
    "slice_psi0_fine": {"grid": [[-2.0, 2.0, 81], [-2.0, 2.0, 81], 0.0]},
    "sample1000": {"sample": 1000, "seed": 0},
}
DEFAULT_EVALUATION = {"critic": "slice_psi0", "policy": "sample1000", "sets": _SLICES}


class Dubins(System):
    """Unicycle in a walled arena with a disc obstacle; safety or reach-avoid (a goal disc)."""

    state_dim = 3
    noise_dim = 3
    control_dim = 1
    periodic = (2,)

    def __init__(
        self,
        name: str = "dubins",
        dt: float = 0.1,
        v: float = 1.0,
        actions: Sequence = (-2.0, 0.0, 2.0),
        sigma: Sequence = (0.2, 0.2, 0.2),
        L: float = 2.0,
        obstacle_center: Sequence = (0.0, 0.0),
        obstacle_radius: float = 0.5,
        problem: str = "safety",
        goal_center: Sequence = (1.25, 0.0),
        goal_radius: float = 0.35,
        omega_D: Sequence | None = None,
        omega_P: Sequence | None = None,
        evaluation: Mapping | None = None,
        state_names: Sequence[str] | None = ("x", "y", "psi"),
    ):
        if not (math.isfinite(v) and v > 0):
            raise ValueError(f"system.v={v} is invalid: need a speed v > 0")
        if not (math.isfinite(L) and L > 0):
            raise ValueError(f"system.L={L} is invalid: need a half-width L > 0")
        sig = _floats(sigma)
        sig = [sig] * 3 if isinstance(sig, float) else sig
        if len(sig) != 3 or any(not (math.isfinite(s) and s >= 0) for s in sig):
            raise ValueError(f"system.sigma must be [s_x, s_y, s_psi] >= 0, got {sigma!r}")
        L = float(L)
        oc = [float(c) for c in obstacle_center]
        orad = float(obstacle_radius)
        if len(oc) != 2 or not orad > 0:
            raise ValueError("system.obstacle_center must be [x, y] and obstacle_radius > 0")
        if max(abs(oc[0]), abs(oc[1])) + orad >= L:
            raise ValueError(f"system.obstacle (center {oc}, radius {orad}) must lie strictly "
                             f"inside the box |x|, |y| < {L}")
        box = [[-L, L], [-L, L], [-math.pi, math.pi]]
        super().__init__(name, dt, _floats(actions),
                         _floats(omega_D) if omega_D is not None else box,
                         _floats(omega_P) if omega_P is not None else box, None,
                         problem=problem,
                         evaluation=DEFAULT_EVALUATION if evaluation is None else evaluation,
                         state_names=state_names)
        self.v = float(v)
        self.sigma = [float(s) for s in sig]
        self.L = L
        self.obstacle_center = oc
        self.obstacle_radius = orad
        self.goal_center: list[float] | None = None
        self.goal_radius: float | None = None
        if self.reach:
            gc = [float(c) for c in goal_center]
            grad = float(goal_radius)
            if len(gc) != 2 or not grad > 0:
                raise ValueError("system.goal_center must be [x, y] and goal_radius > 0")
            if max(abs(gc[0]), abs(gc[1])) + grad >= L or \
                    math.dist(gc, oc) <= grad + orad:
                raise ValueError(f"system.goal (center {gc}, radius {grad}) must lie inside C: "
                                 f"inside the box and clear of the obstacle")
            self.goal_center, self.goal_radius = gc, grad
        self._arena = Arena(L, oc, orad)

    # --- physics ---------------------------------------------------------------------------
    def drift(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        psi = x[..., 2]
        w = u[..., 0].to(x) + torch.zeros_like(psi)
        return torch.stack((self.v * torch.cos(psi), self.v * torch.sin(psi), w), dim=-1)

    @property
    def sigma_diag(self) -> torch.Tensor:
        return torch.tensor(self.sigma, dtype=torch.float64)

    def _obstacle_distance(self, x: torch.Tensor) -> torch.Tensor:
        return self._arena.obstacle_distance(x)

    def signed_distance(self, x: torch.Tensor) -> torch.Tensor:
        return self._arena.signed_distance(x)

    def target_distance(self, x: torch.Tensor) -> torch.Tensor:
        if self.goal_center is None:
            raise NotImplementedError(f"system {self.name!r} is a safety problem: no target")
        gx, gy = self.goal_center
        return self.goal_radius - torch.hypot(x[..., 0] - gx, x[..., 1] - gy)

    def _turn_clearance(self, x: torch.Tensor, side: float) -> torch.Tensor:
        """Clearance of the circle driven at the full turn rate to the ``side`` (+1 left)."""
        w = float(self.actions.abs().max())
        r = self.v / w
        cx = x[..., 0] - side * r * torch.sin(x[..., 2])
        cy = x[..., 1] + side * r * torch.cos(x[..., 2])
        return self.signed_distance(torch.stack((cx, cy, x[..., 2]), dim=-1)) - r

    def nominal(self, x: torch.Tensor) -> torch.Tensor:
        """A hand-made baseline (bang-bang steering, ``omega in {-w, 0, w}``, ``w = max |a|``).

        Safety: circle at the full turn rate (radius ``v / w``) on the side whose circle has
        more clearance (the circle is safe for ever when its clearance is positive).
        Reach-avoid: pure pursuit of the goal's centre (turn towards it unless the heading error
        is below ``w dt / 2``), falling back to the safety circle when the point one turning
        radius ahead has clearance below one turning radius.
        """
        w = float(self.actions.abs().max())
        left, right = self._turn_clearance(x, 1.0), self._turn_clearance(x, -1.0)
        circle = torch.where(left >= right, torch.full_like(left, w), torch.full_like(left, -w))
        if self.goal_center is None:
            return circle[..., None]
        px, py, psi = x[..., 0], x[..., 1], x[..., 2]
        r = self.v / w
        ahead = torch.stack((px + r * torch.cos(psi), py + r * torch.sin(psi), psi), dim=-1)
        blocked = self.signed_distance(ahead) < r
        gx, gy = self.goal_center
        err = torch.atan2(gy - py, gx - px) - psi
        err = torch.remainder(err + math.pi, 2 * math.pi) - math.pi
        pursue = torch.where(err.abs() < 0.5 * w * self.dt, torch.zeros_like(err),
                             w * torch.sign(err))
        return torch.where(blocked, circle, pursue)[..., None]

    @property
    def has_target_points(self) -> bool:
        return self.reach

    # --- boundary points -------------------------------------------------------------------
    def lateral_points(self, u: torch.Tensor) -> torch.Tensor:
        """Points on ``dC`` from ``u [..., 4]``, uniform by arc length over the four faces and
        the obstacle circle: ``u[..., 0]`` picks the piece (by length), ``u[..., 1]`` places
        the point along it, ``u[..., 2]`` gives ``psi = -pi + 2 pi u``; ``u[..., 3]`` unused."""
        p = self._arena.boundary_points(u[..., 0], u[..., 1])
        psi = -math.pi + 2 * math.pi * u[..., 2]
        return torch.cat((p, psi[..., None]), dim=-1)

    def target_points(self, u: torch.Tensor) -> torch.Tensor:
        """Points on the goal circle from ``u [..., 4]``: ``u[..., 0]`` is the angle around the
        circle, ``u[..., 1]`` gives ``psi``; ``u[..., 2:]`` unused."""
        if self.goal_center is None:
            raise NotImplementedError(f"system {self.name!r} is a safety problem: no target")
        gx, gy = self.goal_center
        ang = 2 * math.pi * u[..., 0]
        return torch.stack((gx + self.goal_radius * torch.cos(ang),
                            gy + self.goal_radius * torch.sin(ang),
                            -math.pi + 2 * math.pi * u[..., 1]), dim=-1)

    def describe(self) -> dict:
        d = super().describe()
        d.update(v=self.v, sigma=self.sigma, L=self.L, obstacle_center=self.obstacle_center,
                 obstacle_radius=self.obstacle_radius)
        if self.reach:
            d.update(goal_center=self.goal_center, goal_radius=self.goal_radius)
        return d
