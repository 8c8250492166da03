"""``reach1d``: 1-D reach, ``dX = u dt + sigma dW``, target ``T = {x >= a}``, ``C = R``.

The safe set is the whole real line (``signed_distance`` is the constant :data:`FAR`, so there is
no lateral boundary and nothing is ever unsafe); the problem is ``reach_avoid``: the value is
``P[exists k <= N: X_k >= a]``. The reach probability increases in ``x``, so the optimal control
is the largest action ``u = max(actions)`` everywhere and ``Psi*`` is the first-passage
probability of drifted Brownian motion
(:func:`pirl_cli.systems.analytic.first_passage_probability`). See docs/systems/SYSTEMS.md.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

import numpy as np
import torch

from pirl_cli.systems import analytic
from pirl_cli.systems.base import System
from pirl_cli.systems.interval import _floats

FAR = 1.0e6  # signed distance to the (empty) unsafe set: everywhere safe

DEFAULT_EVALUATION = {
    "critic": "grid25",
    "policy": "grid121",
    "sets": {"grid25": {"grid": [[-4.0, 2.0, 25]]},
             "grid121": {"grid": [[-4.0, 2.0, 121]]},
             "sample200": {"sample": 200, "seed": 0}},
}


class Reach1D(System):
    """Controlled Brownian motion that must reach ``x >= a`` within the horizon (system 2)."""

    state_dim = 1
    noise_dim = 1
    control_dim = 1

    def __init__(
        self,
        name: str = "reach1d",
        dt: float = 0.1,
        sigma: float = 1.0,
        target: float = 2.0,
        actions: Sequence = (-1.0, 0.0, 1.0),
        omega_D: Sequence = ((-4.0, 2.0),),
        omega_P: Sequence = ((-4.0, 2.0),),
        omega_T: Sequence | None = None,
        problem: str = "reach_avoid",
        evaluation: Mapping | None = None,
        state_names: Sequence[str] | None = ("x",),
    ):
        if not (math.isfinite(sigma) and sigma > 0):
            raise ValueError(f"system.sigma={sigma} is invalid: need sigma > 0")
        if not math.isfinite(target):
            raise ValueError(f"system.target={target} is invalid: need a finite level")
        if problem != "reach_avoid":
            raise ValueError(f"system.problem={problem!r}: reach1d is a reach problem "
                             f"(its safe set is the whole line); use reach_avoid")
        a = float(target)
        omega_T = _floats(omega_T) if omega_T is not None else [[[a, a]]]
        super().__init__(name, dt, _floats(actions), _floats(omega_D), _floats(omega_P), None,
                         problem=problem, omega_T=omega_T,
                         evaluation=DEFAULT_EVALUATION if evaluation is None else evaluation,
                         state_names=state_names)
        self.sigma = float(sigma)
        self.target = a
        self.u_best = float(self.actions.max())

    def drift(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        return u.to(x) + 0.0 * x  # (0 * x keeps the graph: d f / d x = 0)

    @property
    def sigma_diag(self) -> torch.Tensor:
        return torch.full((1,), self.sigma, dtype=torch.float64)

    def signed_distance(self, x: torch.Tensor) -> torch.Tensor:
        return torch.full(x.shape[:-1], FAR, dtype=x.dtype, device=x.device)

    def target_distance(self, x: torch.Tensor) -> torch.Tensor:
        return x[..., 0] - self.target

    def nominal(self, x: torch.Tensor) -> torch.Tensor:
        """The optimal control: always the largest action (towards the target)."""
        return torch.full((*x.shape[:-1], 1), self.u_best, dtype=x.dtype, device=x.device)

    def closed_form(self, t: float, x: torch.Tensor) -> torch.Tensor:
        """``P[max_{s <= t} X_s >= a]`` under ``u = max(actions)`` (continuous time)."""
        v = analytic.first_passage_probability(t, x[..., 0].detach().cpu().numpy(),
                                               self.target, mu=self.u_best, sigma=self.sigma)
        return torch.as_tensor(np.asarray(v, dtype=np.float64)).to(x)

    def describe(self) -> dict:
        d = super().describe()
        d.update(sigma=self.sigma, target=self.target)
        return d
