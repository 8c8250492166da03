"""The paper's system (docs/design.md §2; Beard 1997).

``f(x,u) = [-x1^3 - x2, x1 + x2 + u]``, ``sigma = diag(s, s)`` with ``s = 0.2``,
safe set ``C = {|x2| < 1}``.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import torch

from pirl_cli.systems.base import System

# the paper's evaluation grids: Fig. 4a's 10x10 (critic vs MC) and Fig. 1's 100x100
PAPER_EVALUATION = {
    "critic": "eval10",
    "policy": "paper100",
    "sets": {"eval10": {"grid": [[-1.2, 1.2, 10], [-0.9, 0.9, 10]]},
             "paper100": {"grid": [[-1.5, 1.5, 100], [-1.2, 1.2, 100]]}},
}


class Beard(System):
    """Two-state nonlinear system with an unstable equilibrium at the origin."""

    state_dim = 2
    noise_dim = 2
    control_dim = 1

    def __init__(
        self,
        name: str = "beard",
        dt: float = 0.1,
        sigma: float = 0.2,
        actions: Sequence = (-1.0, -0.5, 0.0, 0.5, 1.0),
        omega_D: Sequence = ((-1.5, 1.5), (-1.0, 1.0)),
        omega_P: Sequence = ((-1.5, 1.5), (-0.9, 0.9)),
        omega_B: Sequence = (((-1.5, 1.5), (1.0, 1.0)), ((-1.5, 1.5), (-1.0, -1.0))),
        u_max: float = 1.0,
        evaluation: Mapping | None = None,
    ):
        super().__init__(name, dt, actions, omega_D, omega_P, omega_B,
                         evaluation=PAPER_EVALUATION if evaluation is None else evaluation)
        if sigma < 0:
            raise ValueError(f"system.sigma must be >= 0, got {sigma}")
        self.sigma = float(sigma)
        self.u_max = float(u_max)

    def drift(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        x1, x2 = x[..., 0], x[..., 1]
        uu = u[..., 0]
        return torch.stack((-x1**3 - x2, x1 + x2 + uu), dim=-1)

    def diffusion(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        eye = torch.eye(2, dtype=x.dtype, device=x.device) * self.sigma
        return eye.expand(*x.shape[:-1], 2, 2)

    @property
    def sigma_diag(self) -> torch.Tensor:
        return torch.full((2,), self.sigma, dtype=torch.float64)

    def step_euler(self, x: torch.Tensor, u: torch.Tensor, xi: torch.Tensor) -> torch.Tensor:
        # the base class's step with sigma_diag, written as it always was (same rounding)
        return x + self.dt * self.drift(x, u) + (self.dt ** 0.5 * self.sigma) * xi

    def signed_distance(self, x: torch.Tensor) -> torch.Tensor:
        return 1.0 - x[..., 1].abs()

    def shaping(self, x: torch.Tensor) -> torch.Tensor:
        """The paper's shaping term ``1 - x2^2`` (docs/design.md §3), written as always (the
        default of :meth:`System.shaping` equals it in exact arithmetic, not in its rounding)."""
        return 1.0 - x[..., 1] ** 2

    def nominal(self, x: torch.Tensor) -> torch.Tensor:
        """Feedback linearisation + LQR (paper Fig. 1a), clipped to ``[-u_max, u_max]``."""
        x1, x2 = x[..., 0], x[..., 1]
        z1 = x1
        z2 = -x1**3 + x2
        v = 0.4142 * z1 - 1.3522 * z2
        u = 3 * x1**5 + 3 * x1**2 * x2 - x2 + v
        return torch.clamp(u, -self.u_max, self.u_max)[..., None]

    def describe(self) -> dict:
        d = super().describe()
        d["sigma"] = self.sigma
        d["u_max"] = self.u_max  # the nominal controller's clip: part of any cache key
        return d
