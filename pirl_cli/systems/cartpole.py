"""``cartpole``: the classic cart-pole with noise on the velocities (4-D safety).

State ``x = [x, x_dot, theta, theta_dot]`` (Gymnasium's order; ``theta = 0`` upright, positive
when the pole leans towards ``+x``), control the horizontal force ``F`` on the cart. The
equations of motion are those of Barto, Sutton & Anderson (1983) as corrected by Florian (2007,
"Correct equations for the dynamics of the cart-pole system"), which Gymnasium's
classic-control ``CartPole-v1`` integrates (``gymnasium/envs/classic_control/cartpole.py``,
reference parameters: gravity 9.8, cart 1.0 kg, pole 0.1 kg, half-length 0.5 m, force
magnitude 10 N, ``tau = 0.02`` s, explicit Euler, failure at ``|x| > 2.4`` or
``|theta| > 12 deg``). With ``M`` the cart's mass, ``m`` the pole's, ``l`` the half-length::

    temp       = (F + m l theta_dot^2 sin(theta)) / (M + m)
    theta_acc  = (g sin(theta) - cos(theta) temp) / (l (4/3 - m cos(theta)^2 / (M + m)))
    x_acc      = temp - m l theta_acc cos(theta) / (M + m)

(a uniform rod of half-length ``l``, inertia ``m l^2 / 3`` about its centre, no friction). The
SDE adds ``s_v dW_1`` to ``x_dot`` and ``s_w dW_2`` to ``theta_dot`` (``noise_dim = 2``,
diffusion ``[4, 2]`` with zero rows for the positions). Safe set: the open box
``|x| < x_max``, ``|theta| < theta_max``. The baseline :meth:`CartPole.nominal` is a discrete
LQR about upright (see docs/systems/SYSTEMS.md for its tuning and Monte Carlo safety).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

import numpy as np
import torch

from pirl_cli.systems.base import System
from pirl_cli.systems.interval import _floats

THETA_12DEG = 12 * 2 * math.pi / 360  # Gymnasium's theta_threshold_radians

DEFAULT_EVALUATION = {
    "critic": "slice_theta",
    "policy": "sample1000",
    "sets": {
        # (theta, theta_dot) with the cart at rest in the middle
        "slice_theta": {"grid": [0.0, 0.0, [-0.2, 0.2, 21], [-1.0, 1.0, 21]]},
        # (x, x_dot) with the pole upright at rest
        "slice_x": {"grid": [[-2.3, 2.3, 21], [-1.0, 1.0, 21], 0.0, 0.0]},
        "sample1000": {"sample": 1000, "seed": 0},
    },
}


class CartPole(System):
    """Cart-pole (Gymnasium ``CartPole-v1`` physics) with velocity noise, safety in a box."""

    state_dim = 4
    noise_dim = 2
    control_dim = 1

    def __init__(
        self,
        name: str = "cartpole",
        dt: float = 0.02,
        gravity: float = 9.8,
        masscart: float = 1.0,
        masspole: float = 0.1,
        length: float = 0.5,
        force_mag: float = 10.0,
        action_levels: int = 5,
        actions: Sequence | None = None,
        sigma: Sequence = (0.5, 0.5),
        x_max: float = 2.4,
        theta_max: float = THETA_12DEG,
        lqr_Q: Sequence = (0.1, 0.1, 30.0, 1.0),
        lqr_R: float = 0.01,
        omega_D: Sequence | None = None,
        omega_P: Sequence | None = None,
        omega_B: Sequence | None = None,
        evaluation: Mapping | None = None,
        state_names: Sequence[str] | None = ("x", "x_dot", "theta", "theta_dot"),
    ):
        for key, v in (("gravity", gravity), ("masscart", masscart), ("masspole", masspole),
                       ("length", length), ("force_mag", force_mag), ("x_max", x_max),
                       ("lqr_R", lqr_R)):
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"system.{key}={v} is invalid: need a finite value > 0")
        if not 0 < theta_max < math.pi / 2:
            raise ValueError(f"system.theta_max={theta_max} is invalid: need 0 < it < pi/2")
        sig = _floats(sigma)
        sig = [sig, sig] if isinstance(sig, float) else sig
        if len(sig) != 2 or any(not (math.isfinite(s) and s >= 0) for s in sig):
            raise ValueError(f"system.sigma must be [s_x_dot, s_theta_dot] >= 0, got {sigma!r}")
        q = [float(v) for v in _floats(lqr_Q)]
        if len(q) != 4 or any(not v >= 0 for v in q):
            raise ValueError(f"system.lqr_Q must be 4 weights >= 0 (diag Q), got {lqr_Q!r}")
        xm, tm = float(x_max), float(theta_max)
        dom = [[-xm, xm], [-1.0, 1.0], [-tm, tm], [-1.0, 1.0]]
        omega_D = _floats(omega_D) if omega_D is not None else dom
        omega_P = _floats(omega_P) if omega_P is not None else dom
        if omega_B is None:  # the four faces of C, the other coordinates over omega_P
            omega_B = []
            for i, lim in ((0, xm), (2, tm)):
                for sgn in (-1.0, 1.0):
                    face = [list(side) for side in omega_P]
                    face[i] = [sgn * lim, sgn * lim]
                    omega_B.append(face)
        super().__init__(name, dt, None if actions is None else _floats(actions),
                         omega_D, omega_P, _floats(omega_B),
                         control_box=[[-float(force_mag), float(force_mag)]],
                         action_levels=int(action_levels),
                         evaluation=DEFAULT_EVALUATION if evaluation is None else evaluation,
                         state_names=state_names)
        self.gravity, self.masscart, self.masspole = float(gravity), float(masscart), \
            float(masspole)
        self.length, self.force_mag = float(length), float(force_mag)
        self.sigma = [float(s) for s in sig]
        self.x_max, self.theta_max = xm, tm
        self.lqr_Q, self.lqr_R = q, float(lqr_R)
        self.K = self._lqr_gain()  # [4] float64: u = clip(-K x)

    # --- physics ---------------------------------------------------------------------------
    def accelerations(self, x: torch.Tensor, force: torch.Tensor
                      ) -> tuple[torch.Tensor, torch.Tensor]:
        """``(x_acc, theta_acc)`` of the frictionless cart-pole (Florian 2007, eq. 23-24)."""
        total = self.masscart + self.masspole
        ml = self.masspole * self.length
        th, thd = x[..., 2], x[..., 3]
        sin, cos = torch.sin(th), torch.cos(th)
        temp = (force + ml * thd * thd * sin) / total
        th_acc = (self.gravity * sin - cos * temp) / (
            self.length * (4.0 / 3.0 - self.masspole * cos * cos / total))
        x_acc = temp - ml * th_acc * cos / total
        return x_acc, th_acc

    def drift(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        x_acc, th_acc = self.accelerations(x, u[..., 0].to(x))
        return torch.stack((x[..., 1], x_acc, x[..., 3], th_acc), dim=-1)

    def diffusion(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        return self.sigma_constant.to(x).expand(*x.shape[:-1], 4, 2)

    def step_euler(self, x: torch.Tensor, u: torch.Tensor, xi: torch.Tensor) -> torch.Tensor:
        """:meth:`System.step_euler` (the reference: ``x + dt f(x, u) + sqrt(dt) (xi sigma^T)``
        with :meth:`drift` and :attr:`sigma_constant`) bit for bit, in fewer passes over the
        rows: the Monte Carlo's hot path outside the network (issue 22 item 3; 52 -> 39 ns per
        row of 8192 here). The same floating-point operations in the same order, in place
        where a temporary is not read again, and no ``[N, 4]`` drift or noise tensor:

        - ``sin``, ``cos``: of ``theta``; ``temp = ((theta_dot ml) theta_dot sin + F) / (M + m)``
          (``ml theta_dot = theta_dot ml``: products commute exactly);
        - ``th_acc = (g sin - cos temp) / (l (4/3 - ((m cos) cos) / (M + m)))``, the
          denominator's ``4/3 - d`` as ``-d + 4/3`` (negation is exact);
        - ``x_acc = temp - ((th_acc ml) cos) / (M + m)``;
        - the new state: ``x + dt x_dot``, ``x_dot + dt x_acc + sqrt(dt) (xi_1 s_v)``, ``theta +
          dt theta_dot``, ``theta_dot + dt th_acc + sqrt(dt) (xi_2 s_w)``: the product ``xi
          sigma^T`` has one nonzero per row, so its entries are ``xi_1 s_v``, ``xi_2 s_w`` and
          zeros exactly, and adding a zero changes nothing.

        Pinned to the reference by ``tests/test_systems.py``."""
        total = self.masscart + self.masspole
        ml = self.masspole * self.length
        dt, c = self.dt, self.dt ** 0.5
        xd, th, thd = x[..., 1], x[..., 2], x[..., 3]
        sin, cos = torch.sin(th), torch.cos(th)
        temp = thd * ml
        temp.mul_(thd).mul_(sin).add_(u[..., 0].to(x)).div_(total)
        th_acc = sin.mul_(self.gravity).sub_(cos * temp)  # sin is not read again
        den = cos * self.masspole
        den.mul_(cos).div_(total).neg_().add_(4.0 / 3.0).mul_(self.length)
        th_acc.div_(den)
        x_acc = temp.sub_((th_acc * ml).mul_(cos).div_(total))
        out = torch.empty_like(x)
        torch.add(x[..., 0], xd * dt, out=out[..., 0])
        torch.add(x[..., 2], thd * dt, out=out[..., 2])
        xi = xi.to(x)
        torch.add(xd, x_acc.mul_(dt), out=out[..., 1]).add_((xi[..., 0] * self.sigma[0]).mul_(c))
        torch.add(thd, th_acc.mul_(dt), out=out[..., 3]).add_((xi[..., 1] * self.sigma[1]).mul_(c))
        return out

    @property
    def sigma_constant(self) -> torch.Tensor:
        """Noise on the two accelerations: ``sigma[1, 0] = sigma_xdot``, ``sigma[3, 1] =
        sigma_thetadot``, zeros elsewhere (one nonzero per row, so the step's product ``xi
        sigma^T`` rounds each entry once, as the per-row matrix did)."""
        s = torch.zeros(4, 2, dtype=torch.float64)
        s[1, 0], s[3, 1] = self.sigma[0], self.sigma[1]
        return s

    def signed_distance(self, x: torch.Tensor) -> torch.Tensor:
        return torch.minimum(self.x_max - x[..., 0].abs(), self.theta_max - x[..., 2].abs())

    @property
    def safe_box(self) -> list:
        return [[-self.x_max, self.x_max], [None, None], [-self.theta_max, self.theta_max],
                [None, None]]

    # --- baseline --------------------------------------------------------------------------
    def linearisation(self) -> tuple[np.ndarray, np.ndarray]:
        """``(A, B)`` of ``dx/dt = f(x, u)`` at the upright equilibrium (autograd)."""
        x0 = torch.zeros(4, dtype=torch.float64)
        u0 = torch.zeros(1, dtype=torch.float64)
        A, B = torch.autograd.functional.jacobian(self.drift, (x0, u0))
        return A.numpy(), B.numpy()

    def _lqr_gain(self) -> torch.Tensor:
        """Discrete LQR for the Euler chain ``x' = (I + dt A) x + dt B u``: ``Q = diag(lqr_Q)``,
        ``R = lqr_R``, ``K = (R + B'PB)^-1 B'PA`` from the discrete algebraic Riccati
        equation."""
        from scipy.linalg import solve_discrete_are

        A, B = self.linearisation()
        Ad, Bd = np.eye(4) + self.dt * A, self.dt * B
        Q, R = np.diag(self.lqr_Q), np.array([[self.lqr_R]])
        try:
            P = solve_discrete_are(Ad, Bd, Q, R)
        except (np.linalg.LinAlgError, ValueError) as exc:
            raise ValueError(f"system.lqr_Q={self.lqr_Q}, lqr_R={self.lqr_R}: the Riccati "
                             f"equation has no stabilising solution ({exc}); weight every "
                             f"coordinate of the unstable mode (e.g. lqr_Q[0] > 0)") from None
        K = np.linalg.solve(R + Bd.T @ P @ Bd, Bd.T @ P @ Ad)
        radius = float(np.abs(np.linalg.eigvals(Ad - Bd @ K)).max())
        if not radius < 1.0:
            raise ValueError(f"system.lqr_Q={self.lqr_Q}, lqr_R={self.lqr_R}: the LQR closed "
                             f"loop is not stable (spectral radius {radius:.6f}); weight every "
                             f"coordinate (lqr_Q > 0)")
        return torch.as_tensor(K[0], dtype=torch.float64)

    def nominal(self, x: torch.Tensor) -> torch.Tensor:
        """LQR ``u = clip(-K x, -force_mag, force_mag)`` (continuous force)."""
        u = -(x * self.K.to(x)).sum(-1)
        return torch.clamp(u, -self.force_mag, self.force_mag)[..., None]

    def describe(self) -> dict:
        d = super().describe()
        d.update(gravity=self.gravity, masscart=self.masscart, masspole=self.masspole,
                 length=self.length, force_mag=self.force_mag, sigma=self.sigma,
                 x_max=self.x_max, theta_max=self.theta_max, lqr_Q=self.lqr_Q,
                 lqr_R=self.lqr_R)
        return d
