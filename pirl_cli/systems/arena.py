"""The planar arena with a disc obstacle shared by ``dubins`` and ``planar``: the open square
``|px|, |py| < L`` minus the closed disc ``|p - c| <= r``.

Its signed distance ``min(L - |px|, L - |py|, |p - c| - r)`` (positive inside) and points placed
exactly on its boundary, uniform by arc length over the four faces and the circle, from the
caller's uniforms only (so the boundary sampler's stream is the trainer's).
"""

from __future__ import annotations

import math

import torch


class Arena:
    """The square ``|px|, |py| < L`` minus the disc of ``center`` and ``radius``."""

    def __init__(self, L: float, center: list[float], radius: float):
        self.L, self.center, self.radius = float(L), [float(c) for c in center], float(radius)
        # lengths of the pieces of dC: faces x = -L, x = +L, y = -L, y = +L, the circle
        pieces = torch.tensor([2 * self.L] * 4 + [2 * math.pi * self.radius],
                              dtype=torch.float64)
        self._cum = torch.cumsum(pieces, 0) / pieces.sum()

    def obstacle_distance(self, x: torch.Tensor) -> torch.Tensor:
        """``|p - c| - r`` of the first two coordinates of ``x [..., >=2]``."""
        cx, cy = self.center
        return torch.hypot(x[..., 0] - cx, x[..., 1] - cy) - self.radius

    def signed_distance(self, x: torch.Tensor) -> torch.Tensor:
        walls = torch.minimum(self.L - x[..., 0].abs(), self.L - x[..., 1].abs())
        return torch.minimum(walls, self.obstacle_distance(x))

    def boundary_points(self, u_piece: torch.Tensor, u_along: torch.Tensor) -> torch.Tensor:
        """``[..., 2]`` points on the boundary: ``u_piece`` picks the piece (by length),
        ``u_along`` places the point along it (on a face exactly ``x = +-L`` or ``y = +-L``, on
        the circle at angle ``2 pi u_along``)."""
        L = self.L
        piece = torch.searchsorted(self._cum.to(u_piece), u_piece.contiguous(), right=True)
        piece = piece.clamp(max=4)
        along = -L + 2 * L * u_along
        ang = 2 * math.pi * u_along
        cx, cy = self.center
        side = torch.tensor([-L, L], dtype=u_piece.dtype, device=u_piece.device)
        px = torch.where(piece < 2, side[piece.clamp(max=1)], along)
        py = torch.where(piece < 2, along, side[(piece - 2).clamp(0, 1)])
        circ = piece == 4
        px = torch.where(circ, cx + self.radius * torch.cos(ang), px)
        py = torch.where(circ, cy + self.radius * torch.sin(ang), py)
        return torch.stack((px, py), dim=-1)
