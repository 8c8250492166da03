"""The controlled SDE ``dX = f(X,U) dt + sigma(X,U) dW`` and its problem (docs/design.md §1, 9, 10).

A :class:`System` owns everything that is physics and everything a solver asks of it: drift,
diffusion, the safe set ``C`` (and, for reach-avoid, the target set ``T``) as signed distances,
the finite action set used by DQN and the control box, the sampling domains Omega_D, Omega_P and
the boundary samplers, the time step ``dt``, periodic coordinates, evaluation sets and an
optional baseline controller and closed form. Everything above this layer (problem, trainer,
Monte Carlo, DP) talks to a system only through this interface, so a user adds a system by
subclassing and writing a YAML file with ``_target_`` -- nothing else changes.

All methods are vectorised over leading batch dimensions and work in torch.

Problems (``problem``):

- ``safety``: ``Psi(tau, x) = P[X_0..X_N in C]``;
- ``reach_avoid``: ``P[exists k <= N: X_k in T and X_0..X_k in C]``, ``T`` inside ``C``.

Sets by signed distance, positive inside: ``C = {signed_distance > 0}`` (open: ``dC`` is
unsafe), ``T = {target_distance >= 0}`` (closed: reaching its boundary counts).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

import torch

from pirl_cli.systems.evalsets import EvalSet, build_set

PROBLEMS = ("safety", "reach_avoid")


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


def grid_values(lo: float, hi: float, levels: int) -> torch.Tensor:
    """``linspace(lo, hi, levels)`` in float64, one control input's grid (a single value on a
    degenerate side ``lo == hi``): the system's default action grid and the DP's control grids
    (:func:`pirl_cli.truth.dp.controls.control_values`) alike, so a DQN trained on
    ``action_levels = L`` acts on exactly the controls of the DP over ``L`` levels.

    Computed as ``c + r t_k``, ``t_k = (2 k - (L - 1)) / (L - 1)`` (``c``, ``r`` the side's
    centre and half-width), ends set to ``lo`` and ``hi``: so a symmetric box gives an exactly
    symmetric grid with an exact 0 (odd ``L``), and the grid of ``2 L - 1`` levels contains the
    grid of ``L`` bit for bit (``t`` is the same rounded quotient). (Before, the action grid was
    a float32 ``linspace``: the same numbers for the shipped 5-level grids, 1e-8 off the DP's
    grid for 11 levels.)"""
    lo, hi = float(lo), float(hi)
    if not hi > lo:
        return torch.tensor([lo], dtype=torch.float64)
    n = int(levels)
    k = torch.arange(n, dtype=torch.float64)
    t = (2.0 * k - (n - 1)) / (n - 1)
    v = 0.5 * (lo + hi) + 0.5 * (hi - lo) * t
    v[0], v[-1] = lo, hi
    return v.clamp(lo, hi)


class System:
    """Base class of a controlled SDE with a safety or reach-avoid problem.

    Subclasses set ``state_dim``, ``noise_dim`` and ``control_dim`` and implement
    :meth:`drift`, :meth:`diffusion` (or pass ``sigma_diag``) and :meth:`signed_distance`
    (and :meth:`target_distance` for reach-avoid). Boundary points are sampled on the boxes
    ``omega_B`` (lateral, value 0) and ``omega_T`` (target, value 1) unless a subclass samples
    them itself (:meth:`lateral_points`, :meth:`target_points`: e.g. on a circle).

    Args:
        name: the name saved with every result (checked when a checkpoint is reused).
        dt: the time step of the Euler--Maruyama discretisation.
        actions: the finite action set, a list of scalars or of ``control_dim``-vectors;
            ``None``: a grid of ``action_levels`` values per input over ``control_box``.
        omega_D: box of episode start states.
        omega_P: box of PDE collocation states (and of the terminal boundary points).
        omega_B: list of boxes on the lateral boundary ``dC`` (the value is 0 there), or
            ``None`` when the system samples ``dC`` itself (or C has no boundary).
        problem: ``safety`` or ``reach_avoid``.
        omega_T: list of boxes in ``T`` (on its boundary, say) where the value is 1
            (reach-avoid), or ``None`` when the system samples ``T`` itself.
        control_box: ``[[lo, hi], ...]`` per input (default: the actions' range).
        action_levels: values per input of the default action grid.
        evaluation: ``{critic: NAME, policy: NAME, sets: {NAME: spec}}`` (see
            :mod:`pirl_cli.systems.evalsets`).
        state_names: a name per coordinate for tables and plots.
    """

    state_dim: int = 0
    noise_dim: int = 0
    control_dim: int = 1
    periodic: tuple[int, ...] = ()  # coordinates that are angles: wrapped into [-pi, pi)

    def __init__(
        self,
        name: str,
        dt: float,
        actions: Sequence | None,
        omega_D: Sequence[Sequence[float]],
        omega_P: Sequence[Sequence[float]],
        omega_B: Sequence[Sequence[Sequence[float]]] | None = None,
        *,
        problem: str = "safety",
        omega_T: Sequence[Sequence[Sequence[float]]] | None = None,
        control_box: Sequence[Sequence[float]] | None = None,
        action_levels: int = 5,
        evaluation: Mapping | None = None,
        state_names: Sequence[str] | None = None,
    ):
        if not dt > 0:
            raise ValueError(f"system.dt={dt} is invalid: need a time step > 0")
        if problem not in PROBLEMS:
            raise ValueError(f"system.problem={problem!r} is invalid: use safety or reach_avoid")
        self.name = str(name)
        self.dt = float(dt)
        self.problem = problem
        m = self.control_dim
        if control_box is not None:
            cb = torch.as_tensor([[float(lo), float(hi)] for lo, hi in control_box],
                                 dtype=torch.float64)
            if cb.shape != (m, 2) or bool((cb[:, 1] < cb[:, 0]).any()):
                raise ValueError(f"system.control_box must be {m} pairs [lo, hi] with lo <= hi "
                                 f"(one per control input), got {control_box!r}")
        if actions is None:
            if control_box is None:
                raise ValueError("system.actions is not set: give the finite action set or a "
                                 "control_box to grid")
            levels = [grid_values(lo, hi, int(action_levels)) for lo, hi in cb.tolist()]
            a = torch.cartesian_prod(*levels).reshape(-1, m).to(torch.float64)
        else:
            a = torch.as_tensor([list(v) if isinstance(v, Sequence) else v for v in actions],
                                dtype=torch.float64)
            if a.ndim == 1:
                a = a[:, None]
            if a.ndim != 2 or a.shape[0] < 1 or a.shape[1] != m:
                raise ValueError(f"system.actions must be a non-empty list of {m}-dim controls "
                                 f"(the control dimension), got {list(actions)!r}")
        self.actions = a  # [A, control_dim]
        self.control_box = cb if control_box is not None else torch.stack(
            (a.min(0).values, a.max(0).values), dim=-1)
        if bool(((a < self.control_box[:, 0] - 1e-12) | (a > self.control_box[:, 1] + 1e-12))
                .any()):
            raise ValueError("system.actions lie outside system.control_box")
        self.omega_D = self._box(omega_D, "omega_D")
        self.omega_P = self._box(omega_P, "omega_P")
        self.omega_B = self._union(omega_B, "omega_B") if omega_B is not None else None
        self.omega_T = self._union(omega_T, "omega_T") if omega_T is not None else None
        if problem == "safety" and omega_T is not None:
            raise ValueError("system.omega_T is set but system.problem is safety: a target "
                             "needs problem: reach_avoid")
        names = list(state_names) if state_names is not None else \
            [f"x{i + 1}" for i in range(self.state_dim)]
        if len(names) != self.state_dim:
            raise ValueError(f"system.state_names has {len(names)} names, the state has "
                             f"{self.state_dim} coordinates")
        self.state_names = names
        self.evaluation = dict(evaluation or {})
        self._eval_sets: dict[str, EvalSet] = {}

    def _box(self, bounds, key: str) -> Box:
        try:
            box = Box(bounds)
        except (ValueError, TypeError, RuntimeError) as exc:
            raise ValueError(f"system.{key}: {exc}") from None
        if box.dim != self.state_dim:
            raise ValueError(f"system.{key} has dimension {box.dim}, the state has "
                             f"{self.state_dim} coordinates")
        return box

    def _union(self, boxes, key: str) -> BoxUnion:
        try:
            u = BoxUnion(boxes)
        except (ValueError, TypeError, RuntimeError) as exc:
            raise ValueError(f"system.{key}: {exc}") from None
        if u.dim != self.state_dim:
            raise ValueError(f"system.{key} has dimension {u.dim}, the state has "
                             f"{self.state_dim} coordinates")
        return u

    # --- physics -------------------------------------------------------------------------
    def drift(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """``f(x,u)``: ``x [..., n]``, ``u [..., m]`` -> ``[..., n]``."""
        raise NotImplementedError

    def diffusion(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """``sigma(x,u)``: ``[..., n, w]`` (columns are the noise directions). The default is
        the constant diagonal ``diag(sigma_diag)`` of a system that declares one."""
        sd = self.sigma_diag
        if sd is None:
            raise NotImplementedError(f"system {self.name!r} defines no diffusion")
        return torch.diag_embed(sd.to(x)).expand(*x.shape[:-1], self.state_dim, self.noise_dim)

    @property
    def sigma_diag(self) -> torch.Tensor | None:
        """``[n]`` if ``sigma`` is constant and diagonal (``noise_dim == state_dim``, zeros
        allowed): the DP's exact Gaussian scheme and the step without a matmul use it.
        ``None`` (the default) for any other diffusion."""
        return None

    @property
    def sigma_constant(self) -> torch.Tensor | None:
        """``[n, w]`` if ``sigma`` is the same matrix at every state and control but not
        diagonal (cart-pole's two noise directions, a YAML's ``sigma: [[...], ...]``): the
        Euler--Maruyama step then takes the noise of all rows as one product ``xi sigma^T``
        instead of a ``[n, w]`` matrix per row (issue 22 item 3). ``None`` (the default)
        otherwise."""
        return None

    def signed_distance(self, x: torch.Tensor) -> torch.Tensor:
        """``dist(x, C^c)`` for ``x`` in ``C`` and ``-dist(x, C)`` outside: ``> 0`` iff safe."""
        raise NotImplementedError

    def target_distance(self, x: torch.Tensor) -> torch.Tensor:
        """Signed distance to the target ``T``, ``>= 0`` iff ``x in T`` (reach-avoid)."""
        raise NotImplementedError(f"system {self.name!r} has no target set")

    def nominal(self, x: torch.Tensor) -> torch.Tensor:
        """A baseline (continuous-action) controller ``u(x)``, ``[..., m]``; optional."""
        raise NotImplementedError(f"system {self.name!r} has no nominal controller")

    @property
    def has_nominal(self) -> bool:
        return type(self).nominal is not System.nominal

    def closed_form(self, t: float, x: torch.Tensor) -> torch.Tensor:
        """The continuous-time ``Psi*(t, x)`` where one is known; optional. (It is the limit
        ``dt -> 0`` of the chain's value, not the chain's value: docs/design.md §9.2.)"""
        raise NotImplementedError(f"system {self.name!r} has no closed form")

    @property
    def has_closed_form(self) -> bool:
        return type(self).closed_form is not System.closed_form

    # --- derived ---------------------------------------------------------------------------
    @property
    def num_actions(self) -> int:
        return int(self.actions.shape[0])

    @property
    def reach(self) -> bool:
        return self.problem == "reach_avoid"

    def is_safe(self, x: torch.Tensor) -> torch.Tensor:
        """``1[x in C]`` (C is open: points on ``dC`` are unsafe)."""
        return self.signed_distance(x) > 0

    def in_target(self, x: torch.Tensor) -> torch.Tensor:
        """``1[x in T]`` (closed); all false for a safety problem."""
        if not self.reach:
            return torch.zeros(x.shape[:-1], dtype=torch.bool, device=x.device)
        return self.target_distance(x) >= 0

    def terminal_value(self, x: torch.Tensor, eps: float = 0.0) -> torch.Tensor:
        """``q([0, x], .)``: for safety ``l_eps(x) = max(1 - dist(x, C_eps)/eps, 0)`` (``eps = 0``
        gives ``1[x in C]``); for reach-avoid ``1[x in T]``.

        For ``x in C`` with ``d = dist(x, C^c) < eps`` the distance to ``C_eps`` is ``eps - d``
        (exact for the flat and convex boundaries we ship), so ``l_eps = clip(d/eps, 0, 1)``.
        """
        if self.reach:
            return self.in_target(x).to(x.dtype)
        d = self.signed_distance(x)
        if eps <= 0:
            return (d > 0).to(x.dtype)
        return torch.clamp(d / eps, 0.0, 1.0)

    # --- reward shaping (docs/design.md §3's baseline) -------------------------------------------
    def shaping(self, x: torch.Tensor) -> torch.Tensor:
        """The shaping term ``phi(x)`` of ``algorithm=reward_shaping`` (``r + c phi(x)`` on
        non-terminal steps): ``s (2 - s)`` with ``s = clip(d(x) / d_max, 0, 1)`` the signed
        distance to ``dC`` relative to its largest value on ``omega_P``
        (:attr:`shaping_scale`): 0 on ``dC``, 1 deepest inside, quadratic in the distance.
        On a slab ``{|x_i| < L}`` it is the paper's ``1 - (x_i / L)^2`` (``d = L - |x_i|``):
        beard's ``1 - x2^2`` exactly in exact arithmetic (beard writes that formula itself, so
        its rewards keep their rounding). A system may define its own. Safety problems only
        (:meth:`check_shaping`)."""
        self.check_shaping()
        s = torch.clamp(self.signed_distance(x) / self.shaping_scale, 0.0, 1.0)
        return s * (2.0 - s)

    def check_shaping(self) -> None:
        """A one-line :class:`ValueError` where reward shaping has no meaning: reach-avoid (the
        success is reaching ``T``, not staying away from ``dC``)."""
        if self.reach:
            raise ValueError(f"system {self.name!r} is a reach_avoid problem: reward shaping "
                             f"rewards the distance to dC, which means nothing when success "
                             f"is reaching the target; use algorithm=dqn or pirl")
        if not math.isfinite(self.shaping_scale) or not self.shaping_scale > 0:
            raise ValueError(f"system {self.name!r}: reward shaping needs a finite, positive "
                             f"largest signed distance on omega_P, got {self.shaping_scale}")

    @property
    def shaping_scale(self) -> float:
        """``d_max``: the largest signed distance on a grid of ``omega_P`` (an odd number of
        points per axis, so its centre is on it; beard: 1, at ``x2 = 0``)."""
        if getattr(self, "_shaping_scale", None) is None:
            n = self.state_dim
            k = max(3, min(1025, int(2 ** (16 / n))))
            k -= 1 - k % 2  # odd
            axes = [torch.linspace(float(lo), float(hi), k, dtype=torch.float64)
                    for lo, hi in self.omega_P.tolist()]
            grid = torch.cartesian_prod(*axes).reshape(-1, n)
            self._shaping_scale = float(self.signed_distance(grid).max())
        return self._shaping_scale

    def wrap(self, x: torch.Tensor) -> torch.Tensor:
        """Periodic coordinates into ``[-pi, pi)`` (identity without any)."""
        if not self.periodic:
            return x
        x = x.clone()
        for i in self.periodic:
            x[..., i] = torch.remainder(x[..., i] + math.pi, 2 * math.pi) - math.pi
        return x

    def step_euler(self, x: torch.Tensor, u: torch.Tensor, xi: torch.Tensor) -> torch.Tensor:
        """One Euler--Maruyama step: ``x + dt f + sqrt(dt) sigma xi`` with ``xi [..., w]``
        (periodic coordinates wrapped)."""
        sd = self.sigma_diag
        if sd is not None:  # constant diagonal sigma: no matmul
            noise = sd.to(x) * xi
        elif (S := self.sigma_constant) is not None:  # constant sigma: one [N, w] x [w, n]
            noise = xi @ S.to(x).T
        else:
            noise = (self.diffusion(x, u) @ xi.unsqueeze(-1)).squeeze(-1)
        return self.wrap(x + self.dt * self.drift(x, u) + (self.dt ** 0.5) * noise)

    # --- boundary points (docs/design.md §3: S_B)
    # ---------------------------------------------------
    def lateral_points(self, u: torch.Tensor) -> torch.Tensor:
        """Points on ``dC`` (value 0) from uniforms ``u [..., n + 1]``: on ``omega_B``."""
        if self.omega_B is None:
            raise NotImplementedError(f"system {self.name!r} has no omega_B and samples no dC")
        return self.omega_B.from_unit(u)

    def target_points(self, u: torch.Tensor) -> torch.Tensor:
        """Points of ``T`` (value 1) from uniforms ``u [..., n + 1]``: on ``omega_T``."""
        if self.omega_T is None:
            raise NotImplementedError(f"system {self.name!r} has no omega_T and samples no T")
        return self.omega_T.from_unit(u)

    @property
    def has_lateral(self) -> bool:
        """Whether ``dC`` is sampled (not when C is the whole space, say)."""
        return self.omega_B is not None or type(self).lateral_points is not System.lateral_points

    @property
    def has_target_points(self) -> bool:
        return self.omega_T is not None or type(self).target_points is not System.target_points

    # --- evaluation sets -------------------------------------------------------------------
    def eval_set(self, name: str | None = None) -> EvalSet:
        """A named evaluation set of the YAML's ``evaluation.sets`` (``None``: the critic's)."""
        name = name or self.eval_names()[0]
        sets = self.evaluation.get("sets") or {}
        if name not in sets:
            raise ValueError(f"unknown evaluation set {name!r} of system {self.name!r}; "
                             f"allowed: {', '.join(sets) or 'none (set evaluation.sets)'}")
        if name not in self._eval_sets:
            self._eval_sets[name] = build_set(name, sets[name], self.state_dim,
                                              self.omega_P.tolist())
        return self._eval_sets[name]

    def eval_names(self) -> tuple[str, str]:
        """``(critic set, policy set)`` of ``pirl evaluate``."""
        ev = self.evaluation
        sets = list(ev.get("sets") or {})
        if not sets:
            raise ValueError(f"system {self.name!r} names no evaluation sets "
                             f"(evaluation.sets in its YAML)")
        critic = ev.get("critic") or sets[0]
        return critic, ev.get("policy") or critic

    def describe(self) -> dict:
        """Plain-data summary saved beside results (and part of the DP cache key: a system
        must describe every parameter that changes its dynamics or its sets)."""
        d = {
            "name": self.name,
            "dt": self.dt,
            "state_dim": self.state_dim,
            "noise_dim": self.noise_dim,
            "actions": self.actions.squeeze(-1).tolist() if self.control_dim == 1
            else self.actions.tolist(),
        }
        if self.problem != "safety":
            d["problem"] = self.problem
        if self.periodic:
            d["periodic"] = list(self.periodic)
        return d
