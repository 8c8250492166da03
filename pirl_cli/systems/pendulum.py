"""``pendulum``: a damped, noisy, torque-limited inverted pendulum (2-D safety).

State ``x = [theta, omega]`` (``theta = 0`` upright, ``omega = theta'``)::

    d theta = omega dt + s_theta dW_1
    d omega = ((g / l) sin(theta) - b omega + u / (m l^2)) dt + s_omega dW_2

with ``|u| <= u_max`` from a few torque levels, safe set ``C = {|theta| < theta_max}`` (``omega``
unbounded). The largest angle at which the torque can hold the pendulum still is
``arcsin(u_max / (m g l))``; beyond it (and at large speeds away from upright) the pendulum falls
whatever the controller does, so the safety probability over the horizon goes from ~1 near
upright to ~0. The parameters and the measurements behind them are in docs/systems/SYSTEMS.md.
``theta`` is *not* periodic here: the safe set ``|theta| < theta_max < pi`` never wraps.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

import torch

from pirl_cli.systems.base import System
from pirl_cli.systems.interval import _floats

DEFAULT_EVALUATION = {
    "critic": "grid11",
    "policy": "grid101",
    "sets": {"grid11": {"grid": [[-0.5, 0.5, 11], [-2.0, 2.0, 11]]},
             "grid101": {"grid": [[-0.6, 0.6, 101], [-2.0, 2.0, 101]]},
             "sample1000": {"sample": 1000, "seed": 0}},
}


class Pendulum(System):
    """Inverted pendulum with bounded torque, kept within ``|theta| < theta_max``."""

    state_dim = 2
    noise_dim = 2
    control_dim = 1

    def __init__(
        self,
        name: str = "pendulum",
        dt: float = 0.1,
        g: float = 10.0,
        l: float = 1.0,  # noqa: E741 (the pendulum's length, as in the equations)
        m: float = 1.0,
        b: float = 0.1,
        u_max: float = 4.0,
        action_levels: int = 5,
        actions: Sequence | None = None,
        sigma: Sequence = (0.1, 0.6),
        theta_max: float = 0.6,
        kp: float | None = None,
        kd: float | None = None,
        omega_D: Sequence = ((-0.6, 0.6), (-2.0, 2.0)),
        omega_P: Sequence = ((-0.6, 0.6), (-2.0, 2.0)),
        omega_B: Sequence | None = None,
        evaluation: Mapping | None = None,
        state_names: Sequence[str] | None = ("theta", "omega"),
    ):
        for key, v in (("g", g), ("l", l), ("m", m), ("u_max", u_max)):
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"system.{key}={v} is invalid: need a finite value > 0")
        if not (math.isfinite(b) and b >= 0):
            raise ValueError(f"system.b={b} is invalid: need a damping b >= 0")
        if not 0 < theta_max < math.pi:
            raise ValueError(f"system.theta_max={theta_max} is invalid: need 0 < theta_max < pi")
        sig = _floats(sigma)
        sig = [sig, sig] if isinstance(sig, float) else sig
        if len(sig) != 2 or any(not (math.isfinite(s) and s >= 0) for s in sig):
            raise ValueError(f"system.sigma must be [s_theta, s_omega] >= 0, got {sigma!r}")
        tm = float(theta_max)
        if omega_B is None:  # the two faces theta = +-theta_max, omega over omega_P's range
            w = _floats(omega_P)[1]
            omega_B = [[[-tm, -tm], w], [[tm, tm], w]]
        super().__init__(name, dt, None if actions is None else _floats(actions),
                         _floats(omega_D), _floats(omega_P), _floats(omega_B),
                         control_box=[[-float(u_max), float(u_max)]],
                         action_levels=int(action_levels),
                         evaluation=DEFAULT_EVALUATION if evaluation is None else evaluation,
                         state_names=state_names)
        self.g, self.l, self.m, self.b = float(g), float(l), float(m), float(b)
        self.u_max = float(u_max)
        self.sigma = [float(s) for s in sig]
        self.theta_max = tm
        inertia = self.m * self.l**2
        # saturated PD: closed loop theta'' = -(g/l) theta - 2 sqrt(g/l) omega when unsaturated
        # (natural frequency sqrt(g/l), critically damped)
        self.kp = float(kp) if kp is not None else 2.0 * self.m * self.g * self.l
        self.kd = float(kd) if kd is not None else \
            inertia * max(2.0 * math.sqrt(self.g / self.l) - self.b, 0.0)

    def drift(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        th, om = x[..., 0], x[..., 1]
        acc = (self.g / self.l) * torch.sin(th) - self.b * om + u[..., 0] / (self.m * self.l**2)
        return torch.stack((om, acc), dim=-1)

    @property
    def sigma_diag(self) -> torch.Tensor:
        return torch.tensor(self.sigma, dtype=torch.float64)

    def signed_distance(self, x: torch.Tensor) -> torch.Tensor:
        return self.theta_max - x[..., 0].abs()

    @property
    def safe_box(self) -> list:
        """``C`` as a box for the DP (``omega`` unbounded)."""
        return [[-self.theta_max, self.theta_max], [None, None]]

    def nominal(self, x: torch.Tensor) -> torch.Tensor:
        """Saturated PD ``u = clip(-(kp theta + kd omega), -u_max, u_max)``."""
        u = -(self.kp * x[..., 0] + self.kd * x[..., 1])
        return torch.clamp(u, -self.u_max, self.u_max)[..., None]

    def energy(self, x: torch.Tensor) -> torch.Tensor:
        """``omega^2 / 2 + (g / l) cos(theta)`` per unit inertia: conserved for ``b = u = 0``.

        Not used by pirl itself: it is the invariant the tests check the dynamics against
        (tests/test_systems.py), kept on the system a user may check their own changes with."""
        return 0.5 * x[..., 1] ** 2 + (self.g / self.l) * torch.cos(x[..., 0])

    def describe(self) -> dict:
        d = super().describe()
        d.update(g=self.g, l=self.l, m=self.m, b=self.b, u_max=self.u_max, sigma=self.sigma,
                 theta_max=self.theta_max, kp=self.kp, kd=self.kd)
        return d
