"""``planar``: a point in the plane with a 2-D velocity control (2-D safety, control dim 2).

State ``x = [px, py]``, control ``u = [u_x, u_y]`` in the box ``[-u_max, u_max]^2``::

    dX = u dt + sigma(u) dW,    sigma(u) = sigma sqrt(1 + c |u|^2),    c = control_noise

(a single integrator; ``W`` two independent Brownian motions). With ``c = 0`` (the default) the
noise is constant and diagonal (``sigma_diag = [sigma, sigma]``: the DP's exact scheme) and the
continuous-time optimum is bang-bang per input (``u_i = u_max sign(d_i V)``, a corner of the
box, which the default 5 x 5 action grid contains); with ``c > 0`` large controls add noise, the
diffusion depends on ``u`` (``sigma_diag`` is ``None``) and the optimum is interior.

The safe set is the open arena ``|px|, |py| < L`` minus the closed obstacle disc
``|p - c_obs| <= r_obs``, signed distance ``min(L - |px|, L - |py|, |p - c_obs| - r_obs)`` (as in
:mod:`pirl_cli.systems.dubins`). Boundary points are placed exactly on the four faces and the
circle (:meth:`Planar.lateral_points`) from the caller's uniforms only. Parameters and
measurements: docs/systems/SYSTEMS.md.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

import torch

from pirl_cli.systems.arena import Arena
from pirl_cli.systems.base import System
from pirl_cli.systems.interval import _floats

DEFAULT_EVALUATION = {
    "critic": "grid21",
    "policy": "grid81",
    "sets": {"grid21": {"grid": [[-2.0, 2.0, 21], [-2.0, 2.0, 21]]},
             "grid81": {"grid": [[-2.0, 2.0, 81], [-2.0, 2.0, 81]]},
             "sample1000": {"sample": 1000, "seed": 0}},
}


class Planar(System):
    """Planar single integrator with a 2-D velocity control in a walled arena with a disc
    obstacle (issue 13: a control of dimension 2)."""

    state_dim = 2
    noise_dim = 2
    control_dim = 2

    def __init__(
        self,
        name: str = "planar",
        dt: float = 0.1,
        u_max: float = 1.0,
        action_levels: int = 5,
        actions: Sequence | None = None,
        sigma: float = 0.5,
        control_noise: float = 0.0,
        L: float = 2.0,
        obstacle_center: Sequence = (0.0, 0.0),
        obstacle_radius: float = 0.6,
        omega_D: Sequence | None = None,
        omega_P: Sequence | None = None,
        evaluation: Mapping | None = None,
        state_names: Sequence[str] | None = ("x", "y"),
    ):
        if not (math.isfinite(u_max) and u_max > 0):
            raise ValueError(f"system.u_max={u_max} is invalid: need a speed limit u_max > 0")
        if not (math.isfinite(sigma) and sigma > 0):
            raise ValueError(f"system.sigma={sigma} is invalid: need sigma > 0")
        if not (math.isfinite(control_noise) and control_noise >= 0):
            raise ValueError(f"system.control_noise={control_noise} is invalid: need c >= 0")
        if not (math.isfinite(L) and L > 0):
            raise ValueError(f"system.L={L} is invalid: need a half-width L > 0")
        if int(action_levels) != action_levels or action_levels < 2:
            raise ValueError(f"system.action_levels={action_levels} is invalid: need an integer "
                             f">= 2 (values per input of the action grid)")
        L = float(L)
        oc = [float(c) for c in obstacle_center]
        orad = float(obstacle_radius)
        if len(oc) != 2 or not (math.isfinite(orad) and orad > 0):
            raise ValueError("system.obstacle_center must be [x, y] and obstacle_radius > 0")
        if max(abs(oc[0]), abs(oc[1])) + orad >= L:
            raise ValueError(f"system.obstacle (center {oc}, radius {orad}) must lie strictly "
                             f"inside the box |x|, |y| < {L}")
        box = [[-L, L], [-L, L]]
        um = float(u_max)
        super().__init__(name, dt, None if actions is None else _floats(actions),
                         _floats(omega_D) if omega_D is not None else box,
                         _floats(omega_P) if omega_P is not None else box, None,
                         control_box=[[-um, um], [-um, um]],
                         action_levels=int(action_levels),
                         evaluation=DEFAULT_EVALUATION if evaluation is None else evaluation,
                         state_names=state_names)
        self.u_max = um
        self.sigma = float(sigma)
        self.control_noise = float(control_noise)
        self.L = L
        self.obstacle_center = oc
        self.obstacle_radius = orad
        self._arena = Arena(L, oc, orad)

    # --- physics ---------------------------------------------------------------------------
    def drift(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        return u.to(x) + 0.0 * x  # (0 * x keeps the graph: d f / d x = 0)

    def diffusion(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        eye = torch.eye(2, dtype=x.dtype, device=x.device)
        if self.control_noise == 0.0:
            return (self.sigma * eye).expand(*x.shape[:-1], 2, 2)
        uu = u.to(x) + torch.zeros_like(x)
        s = self.sigma * torch.sqrt(1.0 + self.control_noise * (uu * uu).sum(-1))
        return s[..., None, None] * eye

    @property
    def sigma_diag(self) -> torch.Tensor | None:
        if self.control_noise != 0.0:
            return None  # sigma depends on u
        return torch.full((2,), self.sigma, dtype=torch.float64)

    def _obstacle_distance(self, x: torch.Tensor) -> torch.Tensor:
        return self._arena.obstacle_distance(x)

    def signed_distance(self, x: torch.Tensor) -> torch.Tensor:
        return self._arena.signed_distance(x)

    def nominal(self, x: torch.Tensor) -> torch.Tensor:
        """A hand-made baseline: move away from the nearest unsafe boundary at full speed.

        The direction is the gradient of the nearest piece's distance (``-sign(px)`` from the
        nearer of the faces ``x = +-L``, likewise in ``y``, or radially out of the obstacle),
        scaled so that its larger component is ``u_max`` (the fastest motion the box allows in
        that direction). At the obstacle's centre the direction is +x."""
        L = self.L
        px, py = x[..., 0], x[..., 1]
        cx, cy = self.obstacle_center
        dxw, dyw = L - px.abs(), L - py.abs()
        dob = self._obstacle_distance(x)
        one = torch.ones_like(px)
        sx = torch.where(px >= 0, -one, one)
        sy = torch.where(py >= 0, -one, one)
        zero = torch.zeros_like(px)
        rx, ry = px - cx, py - cy
        rn = torch.hypot(rx, ry)
        ox = torch.where(rn > 0, rx / rn.clamp_min(1e-300), one)
        oy = torch.where(rn > 0, ry / rn.clamp_min(1e-300), zero)
        gx = torch.where(dxw <= dyw, sx, zero)
        gy = torch.where(dxw <= dyw, zero, sy)
        obs = dob < torch.minimum(dxw, dyw)
        gx = torch.where(obs, ox, gx)
        gy = torch.where(obs, oy, gy)
        scale = self.u_max / torch.maximum(gx.abs(), gy.abs())
        return torch.stack((gx * scale, gy * scale), dim=-1)

    # --- boundary points -------------------------------------------------------------------
    def lateral_points(self, u: torch.Tensor) -> torch.Tensor:
        """Points on ``dC`` from ``u [..., 3]``, uniform by arc length over the four faces and
        the obstacle circle: ``u[..., 0]`` picks the piece (by length), ``u[..., 1]`` places
        the point along it (on a face exactly ``x = +-L`` or ``y = +-L``; on the circle at angle
        ``2 pi u``); ``u[..., 2]`` is unused."""
        p = self._arena.boundary_points(u[..., 0], u[..., 1])
        return p

    def describe(self) -> dict:
        d = super().describe()
        d.update(u_max=self.u_max, sigma=self.sigma, control_noise=self.control_noise, L=self.L,
                 obstacle_center=self.obstacle_center, obstacle_radius=self.obstacle_radius)
        return d
