"""The controlled SDE ``dX = f(X,U) dt + sigma(X,U) dW`` and its safe set (DESIGN section 1).

A :class:`System` owns everything that is physics: drift, diffusion, the safe set ``C`` (as a
signed distance), the finite action set used by DQN, the sampling domains Omega_D, Omega_P and
Omega_B, the time step ``dt`` and an optional nominal controller. Everything above this layer
(problem, trainer, Monte Carlo, DP) talks to a system only through this interface, so a user adds
a system by subclassing and writing a YAML file with ``_target_`` -- no trainer change.

All methods are vectorised over leading batch dimensions and work in torch.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch


class Box:
    """An axis-aligned box ``prod_i [lo_i, hi_i]``; ``lo_i == hi_i`` gives a degenerate face."""

    def __init__(self, bounds: Sequence[Sequence[float]]):
        b = torch.as_tensor([[float(lo), float(hi)] for lo, hi in bounds], dtype=torch.float64)
        if b.ndim != 2 or b.shape[1] != 2:
            raise ValueError(f"a box is a list of [lo, hi] pairs, got {bounds!r}")
        if bool((b[:, 1] < b[:, 0]).any()):
            raise ValueError(f"box {bounds!r} has hi < lo; write each side as [lo, hi], lo <= hi")
        self.bounds = b

    @property
    def dim(self) -> int:
        return int(self.bounds.shape[0])

    @property
    def lo(self) -> torch.Tensor:
        return self.bounds[:, 0]

    @property
    def hi(self) -> torch.Tensor:
        return self.bounds[:, 1]

    def from_unit(self, u: torch.Tensor) -> torch.Tensor:
        """Map ``u in [0,1)^dim`` (last axis) affinely onto the box."""
        lo = self.lo.to(u)
        return lo + u * (self.hi.to(u) - lo)

    def tolist(self) -> list[list[float]]:
        return self.bounds.tolist()


class BoxUnion:
    """A finite union of equally weighted boxes (Omega_B for a box-shaped safe set, say)."""

    def __init__(self, boxes: Sequence[Sequence[Sequence[float]]]):
        self.boxes = [Box(b) for b in boxes]
        if not self.boxes:
            raise ValueError("a box union needs at least one box")
        dims = {b.dim for b in self.boxes}
        if len(dims) != 1:
            raise ValueError(f"boxes of a union must share one dimension, not {sorted(dims)}")
        self.dim = dims.pop()
        self._lo = torch.stack([b.lo for b in self.boxes])  # [nb, dim]
        self._hi = torch.stack([b.hi for b in self.boxes])

    def from_unit(self, u: torch.Tensor) -> torch.Tensor:
        """Map ``u in [0,1)^(dim+1)``: coordinate 0 picks a box, the rest place the point."""
        nb = len(self.boxes)
        idx = torch.clamp((u[..., 0] * nb).long(), max=nb - 1)
        lo = self._lo.to(u)[idx]
        hi = self._hi.to(u)[idx]
        return lo + u[..., 1:] * (hi - lo)


class System:
    """Base class of a controlled SDE with a safe set.

    Subclasses set ``state_dim``, ``noise_dim`` and ``control_dim`` and implement
    :meth:`drift`, :meth:`diffusion` and :meth:`signed_distance`.

    Args:
        name: the name saved with every result (checked when a checkpoint is reused).
        dt: the time step of the Euler--Maruyama discretisation.
        actions: the finite action set, a list of scalars or of ``control_dim``-vectors.
        omega_D: box of episode start states.
        omega_P: box of PDE collocation states (and of the terminal boundary points).
        omega_B: list of boxes on the lateral boundary ``dC`` (the value is 0 there).
    """

    state_dim: int = 0
    noise_dim: int = 0
    control_dim: int = 1

    def __init__(
        self,
        name: str,
        dt: float,
        actions: Sequence,
        omega_D: Sequence[Sequence[float]],
        omega_P: Sequence[Sequence[float]],
        omega_B: Sequence[Sequence[Sequence[float]]],
    ):
        if not dt > 0:
            raise ValueError(f"system.dt must be > 0, got {dt}")
        self.name = str(name)
        self.dt = float(dt)
        a = torch.as_tensor(list(actions), dtype=torch.float64)
        if a.ndim == 1:
            a = a[:, None]
        if a.ndim != 2 or a.shape[0] < 1 or a.shape[1] != self.control_dim:
            raise ValueError(
                f"system.actions must be a non-empty list of {self.control_dim}-dim controls"
            )
        self.actions = a  # [A, control_dim]
        self.omega_D = Box(omega_D)
        self.omega_P = Box(omega_P)
        self.omega_B = BoxUnion(omega_B)
        for nm, d in (("omega_D", self.omega_D.dim), ("omega_P", self.omega_P.dim),
                      ("omega_B", self.omega_B.dim)):
            if d != self.state_dim:
                raise ValueError(f"system.{nm} has dimension {d}, the state has {self.state_dim}")

    # --- physics -------------------------------------------------------------------------
    def drift(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """``f(x,u)``: ``x [..., n]``, ``u [..., m]`` -> ``[..., n]``."""
        raise NotImplementedError

    def diffusion(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """``sigma(x,u)``: ``[..., n, w]`` (columns are the noise directions)."""
        raise NotImplementedError

    def signed_distance(self, x: torch.Tensor) -> torch.Tensor:
        """``dist(x, C^c)`` for ``x`` in ``C`` and ``-dist(x, C)`` outside: ``> 0`` iff safe."""
        raise NotImplementedError

    def nominal(self, x: torch.Tensor) -> torch.Tensor:
        """A nominal (continuous-action) controller ``u(x)``, ``[..., m]``; optional."""
        raise NotImplementedError(f"system {self.name!r} has no nominal controller")

    @property
    def has_nominal(self) -> bool:
        return type(self).nominal is not System.nominal

    # --- derived ---------------------------------------------------------------------------
    @property
    def num_actions(self) -> int:
        return int(self.actions.shape[0])

    def is_safe(self, x: torch.Tensor) -> torch.Tensor:
        """``1[x in C]`` (C is open: points on ``dC`` are unsafe)."""
        return self.signed_distance(x) > 0

    def terminal_value(self, x: torch.Tensor, eps: float = 0.0) -> torch.Tensor:
        """``l_eps(x) = max(1 - dist(x, C_eps)/eps, 0)``; ``eps = 0`` gives ``1[x in C]``.

        For ``x in C`` with ``d = dist(x, C^c) < eps`` the distance to ``C_eps`` is ``eps - d``
        (exact for the flat and convex boundaries we ship), so ``l_eps = clip(d/eps, 0, 1)``.
        """
        d = self.signed_distance(x)
        if eps <= 0:
            return (d > 0).to(x.dtype)
        return torch.clamp(d / eps, 0.0, 1.0)

    def step_euler(self, x: torch.Tensor, u: torch.Tensor, xi: torch.Tensor) -> torch.Tensor:
        """One Euler--Maruyama step: ``x + dt f + sqrt(dt) sigma xi`` with ``xi [..., w]``."""
        sig = self.diffusion(x, u)
        noise = (sig @ xi.unsqueeze(-1)).squeeze(-1)
        return x + self.dt * self.drift(x, u) + (self.dt ** 0.5) * noise

    def describe(self) -> dict:
        """Plain-data summary saved beside results."""
        return {
            "name": self.name,
            "dt": self.dt,
            "state_dim": self.state_dim,
            "noise_dim": self.noise_dim,
            "actions": self.actions.squeeze(-1).tolist() if self.control_dim == 1
            else self.actions.tolist(),
        }
