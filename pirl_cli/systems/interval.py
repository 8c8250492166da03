"""``interval``: 1-D safety, ``dX = u dt + sigma(u) dW`` on the safe set ``C = (-L, L)``.

``sigma(u) = sigma * sqrt(1 + c u^2)`` with ``c = control_noise`` (default 0: additive noise).
With ``c = 0`` the continuous-time optimum is bang-bang towards the centre and ``Psi*`` has the
closed form :func:`pirl_cli.systems.analytic.interval_safety`; with ``c > 0`` large controls add
noise, the diffusion depends on ``u`` and there is no closed form (nor a constant ``sigma_diag``).
See docs/systems/SYSTEMS.md.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

import numpy as np
import torch

from pirl_cli.systems import analytic
from pirl_cli.systems.base import System

DEFAULT_EVALUATION = {
    "critic": "grid19",
    "policy": "grid99",
    "sets": {"grid19": {"grid": [[-0.9, 0.9, 19]]},
             "grid99": {"grid": [[-0.98, 0.98, 99]]},
             "sample200": {"sample": 200, "seed": 0}},
}


def _floats(v) -> list:
    """Plain nested lists of floats from YAML (ListConfig) or Python sequences."""
    if isinstance(v, int | float):
        return float(v)
    return [_floats(e) for e in v]


class Interval(System):
    """Controlled Brownian motion kept inside ``(-L, L)`` (issue 12, system 1)."""

    state_dim = 1
    noise_dim = 1
    control_dim = 1

    def __init__(
        self,
        name: str = "interval",
        dt: float = 0.1,
        sigma: float = 0.8,
        control_noise: float = 0.0,
        L: float = 1.0,
        actions: Sequence = (-1.0, -0.5, 0.0, 0.5, 1.0),
        omega_D: Sequence | None = None,
        omega_P: Sequence | None = None,
        omega_B: Sequence | None = None,
        evaluation: Mapping | None = None,
        state_names: Sequence[str] | None = ("x",),
    ):
        if not (math.isfinite(sigma) and sigma > 0):
            raise ValueError(f"system.sigma={sigma} is invalid: need sigma > 0")
        if not (math.isfinite(control_noise) and control_noise >= 0):
            raise ValueError(f"system.control_noise={control_noise} is invalid: need c >= 0")
        if not (math.isfinite(L) and L > 0):
            raise ValueError(f"system.L={L} is invalid: need a half-width L > 0")
        L = float(L)
        omega_D = _floats(omega_D) if omega_D is not None else [[-L, L]]
        omega_P = _floats(omega_P) if omega_P is not None else [[-0.9 * L, 0.9 * L]]
        omega_B = _floats(omega_B) if omega_B is not None else [[[-L, -L]], [[L, L]]]
        super().__init__(name, dt, _floats(actions), omega_D, omega_P, omega_B,
                         evaluation=DEFAULT_EVALUATION if evaluation is None else evaluation,
                         state_names=state_names)
        self.sigma = float(sigma)
        self.control_noise = float(control_noise)
        self.L = L
        self.u_max = float(self.actions.abs().max())

    # --- physics ---------------------------------------------------------------------------
    def drift(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        return u.to(x) + 0.0 * x  # (0 * x keeps the graph: d f / d x = 0)

    def diffusion(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        if self.control_noise == 0.0:
            return torch.full((*x.shape[:-1], 1, 1), self.sigma, dtype=x.dtype, device=x.device)
        uu = u.to(x) + torch.zeros_like(x)
        s = self.sigma * torch.sqrt(1.0 + self.control_noise * uu * uu)
        return s[..., None]

    @property
    def sigma_diag(self) -> torch.Tensor | None:
        if self.control_noise != 0.0:
            return None  # sigma depends on u
        return torch.full((1,), self.sigma, dtype=torch.float64)

    def signed_distance(self, x: torch.Tensor) -> torch.Tensor:
        return self.L - x[..., 0].abs()

    def nominal(self, x: torch.Tensor) -> torch.Tensor:
        """Bang-bang towards the centre, ``u = -u_max sign(x)`` (the continuous-time optimum
        for ``c = 0``; 0 at ``x = 0``)."""
        return -self.u_max * torch.sign(x)

    # --- closed form -------------------------------------------------------------------------
    @property
    def has_closed_form(self) -> bool:
        return self.control_noise == 0.0

    def closed_form(self, t: float, x: torch.Tensor) -> torch.Tensor:
        """``Psi*(t, x)`` of the continuous-time problem (:func:`analytic.interval_safety`,
        ``u_max = max |a|``), ``x [..., 1]`` -> ``[...]``."""
        if self.control_noise != 0.0:
            raise NotImplementedError(
                f"system {self.name!r}: no closed form with control_noise="
                f"{self.control_noise} > 0 (the noise depends on u); use the DP (pirl solve)")
        v = analytic.interval_safety(t, x[..., 0].detach().cpu().numpy(), self.u_max,
                                     self.sigma, self.L)
        return torch.as_tensor(np.asarray(v, dtype=np.float64)).to(x)

    def describe(self) -> dict:
        d = super().describe()
        d.update(sigma=self.sigma, control_noise=self.control_noise, L=self.L)
        return d
