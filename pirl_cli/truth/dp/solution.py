"""The DP solution: values at arbitrary states, q-values, the greedy policy, evaluation sets."""

from __future__ import annotations

from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import torch

from pirl_cli.truth.dp.chain import step_means
from pirl_cli.truth.dp.gaussian import direct_expect, eval_smoothed, gh_expect, smooth_table
from pirl_cli.truth.dp.grid import Axis, augment, gather_eval, linear_part

_CHUNK = 2**17  # points per chunk in evaluations
_SMOOTH_CACHE = 2**26  # entries of smoothed tables kept (older ones are dropped)

Policy = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]
"""``policy(n_remaining: LongTensor [B], x: Tensor [B, n]) -> u: Tensor [B, m]``."""


@dataclass
class DPSolution:
    """Result of :func:`pirl_cli.truth.dp.solve`.

    Attributes:
        axes: the grid node coordinates per state axis (``axes[i]`` float64 arrays; a periodic
            axis has ``K`` nodes ``-pi + 2 pi k / K``).
        V: ``[N+1, *grid]`` node values of ``g_n``, the continuation value whose interpolant
            gives ``V_n = 1[x in T] + 1[x in C \\ T] I[g_n](x)`` (safety: ``T`` empty). On nodes
            on ``dC`` the limit from inside ``C``, on a target face the limit from outside
            ``T``; on nodes outside ``C \\ T`` (in an obstacle or target) the value the
            recursion gives there, continuous across the boundary.
        greedy: ``[N, *grid]`` greedy action indices; ``greedy[n-1]`` is the action maximising
            ``E[V_{n-1}(x')]`` with ``n`` steps to go.
        settings: plain-data description (system, dt, integrator, resolution, box, scheme, ...).
        system: the system (``None`` for a loaded solution without one: then only
            :meth:`value` works, and only for sets without curved parts).
    """

    axes: list[np.ndarray]
    V: np.ndarray
    greedy: np.ndarray
    settings: dict
    system: object | None = None
    _ax: list[Axis] = field(default_factory=list, repr=False)
    _frac: object = field(default=None, repr=False)  # None: unknown; False: no curved part
    _smoothed: OrderedDict = field(default_factory=OrderedDict, repr=False)
    _grp: list = field(default_factory=list, repr=False)  # exact scheme: (actions, axes)
    _sm: object = field(default=None, repr=False)  # sub-cell refinement: (fine axes, prolongation)

    @property
    def n_steps(self) -> int:
        return int(self.V.shape[0] - 1)

    @property
    def problem(self) -> str:
        return self.settings.get("problem", "safety")

    @property
    def curved(self) -> bool:
        return "curved" in self.settings

    # --- internals ---------------------------------------------------------------------------
    def _axes(self) -> list[Axis]:
        if not self._ax:
            from pirl_cli.truth.dp.tables import build_axes

            self._ax = build_axes(self.settings, self.axes)
        return self._ax

    def _groups(self) -> list:
        """The exact scheme's smoothings, one per noise level (:func:`~.tables.action_groups`)."""
        if not self._grp:
            from pirl_cli.truth.dp.tables import action_groups

            fine, prol = self._smoothing()
            self._grp = action_groups(self.settings, [ax.nodes.numpy() for ax in fine]
                                      if prol is not None else self.axes, fine)
        return self._grp

    def _smoothing(self) -> tuple[list[Axis], object]:
        """The axes of the table the DP smooths and the prolongation onto them (sub-cell
        refinement of curved sets, :func:`~.tables.smoothing_grid`; else the grid's own)."""
        if self._sm is None:
            from pirl_cli.truth.dp.tables import build_axes, smoothing_grid

            fine, prol = smoothing_grid(self.settings, self.axes)
            self._sm = (self._axes(), None) if prol is None else \
                (build_axes(self.settings, fine), prol)
        return self._sm

    def _fractions(self):
        if self._frac is None:
            if not self.curved:
                self._frac = False
            else:
                from pirl_cli.truth.dp.sets import fractions

                self._frac = fractions(self._need_system(), self._smoothing()[0],
                                       self.settings["curved"]["subsamples"])
        return self._frac

    def _table(self, n: int, ghost: bool = False) -> torch.Tensor:
        """The augmented node table of ``V_n``'s representation (what the DP smooths)."""
        from pirl_cli.truth.dp.tables import node_table

        g = torch.from_numpy(np.ascontiguousarray(self.V[n]))
        sharp = self.settings.get("sharpen", False)
        fine, prol = self._smoothing()
        return augment(node_table(g, self._fractions(), self._axes(), sharp, prol), fine,
                       ghost=ghost)

    def _check_n(self, n: int, lo: int) -> None:
        if int(n) != n or not lo <= n <= self.n_steps:
            raise ValueError(f"n must be an integer in [{lo}, {self.n_steps}], got {n!r}")

    def _need_system(self):
        if self.system is None:
            raise ValueError("this DP solution has no system; load_solution(path, system=...)")
        return self.system

    def _smooth(self, n: int, group: int = 0) -> torch.Tensor:
        """``S_n`` on the z grid (exact scheme) of noise level ``group`` (:meth:`_groups`),
        cached (the most recent ones)."""
        key = (n, group)
        if key in self._smoothed:
            self._smoothed.move_to_end(key)
            return self._smoothed[key]
        S = smooth_table(self._table(n), self._groups()[group][1])
        self._smoothed[key] = S
        while len(self._smoothed) > 1 and \
                sum(t.numel() for t in self._smoothed.values()) > _SMOOTH_CACHE:
            self._smoothed.popitem(last=False)
        return S

    def _prep(self, x) -> tuple[torch.Tensor, torch.dtype]:
        x = torch.as_tensor(x)
        dt = x.dtype if x.is_floating_point() else torch.float64
        return x.to(torch.float64).reshape(-1, len(self.axes)), dt

    # --- evaluation --------------------------------------------------------------------------
    def value(self, n: int, x: torch.Tensor, lookahead: bool | None = None) -> torch.Tensor:
        """``V_n(x)``: ``x [B, d]`` -> ``[B]`` (x's dtype); 1 in ``T``, 0 outside ``C``.

        With the system (``lookahead`` default ``True`` then) and ``n >= 1``: one DP step taken
        at ``x`` itself, ``max_a E[V_{n-1}(x')]`` (:meth:`q_values`, the greedy policy's own
        values), which at a grid node is the node value ``g_n`` and between nodes avoids the
        interpolation error of ``g_n`` (``O(h^2)``, large near ``dC`` and ``dT`` where ``g``
        bends: up to 5e-3 in the mean near a wall or an obstacle on a grid of ``h ~ s``).
        Beyond an open end of the grid box: the value at the nearest point of the box (the
        constant extension). Without a system (a loaded solution), with ``lookahead=False``
        or at ``n = 0``: the interpolant of the node values ``I[g_n](x)`` with the faces of
        ``C`` and of a half-space target applied exactly. Curved parts of ``C`` or ``T`` by
        the system's own indicators at ``x`` (so a curved set needs the system).
        """
        self._check_n(n, 0)
        xx, dt = self._prep(x)
        if lookahead is None:
            lookahead = self.system is not None
        if lookahead and n >= 1:
            system = self._need_system()
            xc = xx.clone()  # beyond an open end the value is extended constantly, as I[g_n]
            for i, ax in enumerate(self._axes()):
                if not ax.periodic:
                    xc[:, i] = xc[:, i].clamp(ax.lo, ax.hi)
            out = self.q_values(n, xc).max(-1).values.clamp(0.0, 1.0)
            xw = system.wrap(xx)
            safe = system.is_safe(xw)
            tgt = system.in_target(xw) & safe if system.reach else torch.zeros_like(safe)
            return torch.where(tgt, 1.0, torch.where(safe, out, 0.0)).to(dt)
        table = torch.from_numpy(np.ascontiguousarray(self.V[n]))
        axes = self._axes()
        table = augment(table, axes, ghost=True)
        out = torch.empty(xx.shape[0], dtype=torch.float64)
        for c0 in range(0, xx.shape[0], _CHUNK):
            xc = xx[c0:c0 + _CHUNK]
            parts = [linear_part(ax, xc[:, i]) for i, ax in enumerate(axes)]
            out[c0:c0 + _CHUNK] = gather_eval(table, parts)
        if self.curved:
            system = self._need_system()
            xw = system.wrap(xx)
            safe = system.is_safe(xw)
            tgt = system.in_target(xw) & safe if system.reach else torch.zeros_like(safe)
            out = torch.where(tgt, 1.0, torch.where(safe, out, 0.0))
        return out.to(dt)

    def q_values(self, n: int, x: torch.Tensor, exact: bool = False) -> torch.Tensor:
        """``E[V_{n-1}(x') | x, a]`` for every action: ``x [B, d]`` -> ``[B, A]``, ``n >= 1``.

        Computed on the fly at arbitrary ``x`` (not a node lookup): the exact scheme evaluates
        the exactly smoothed ``S_{n-1}`` at the means by cubic interpolation on its fine grid
        (error <= 1.6e-5 worst case at zfactor 8, ~3e-6 seen); ``exact=True`` instead sums the
        closed-form hat expectations over all nodes (slow; for checks). The Gauss--Hermite
        scheme applies its quadrature. At grid nodes ``g_n = max_a q_values(n, x)``.
        """
        self._check_n(n, 1)
        system = self._need_system()
        xx, dt = self._prep(x)
        axes = self._axes()
        s = self.settings
        A = system.num_actions
        out = torch.empty(xx.shape[0], A, dtype=torch.float64)
        if s["scheme"] == "gauss-hermite" or exact:
            table = self._table(n - 1, ghost=s["scheme"] == "gauss-hermite")
        if s["scheme"] == "gauss-hermite":
            per = max(2**20 // (A * s["gh_order"] ** system.noise_dim), 1)
        else:
            per = max((1024 if exact else _CHUNK) // A, 1)
        for c0 in range(0, xx.shape[0], per):
            xc = xx[c0:c0 + per]
            means = step_means(system, xc, s["integrator"], s["substeps"])  # [b, A, d]
            if s["scheme"] == "gauss-hermite":
                q = gh_expect(system, table, axes, xc, means, s["gh_order"])
            else:  # exact scheme: per noise level (one when sigma is constant)
                q = torch.empty(means.shape[:2], dtype=torch.float64)
                for k, (idx, gax) in enumerate(self._groups()):
                    mk = means[:, idx]
                    q[:, idx] = direct_expect(table, gax, mk) if exact else \
                        eval_smoothed(self._smooth(n - 1, k), gax, mk)
            out[c0:c0 + xc.shape[0]] = q
        return out.to(dt)

    def policy(self) -> Policy:
        """Greedy policy on :meth:`q_values` with ``n`` steps to go (action 0 at ``n = 0``)."""
        system = self._need_system()
        acts = system.actions
        n_max = self.n_steps

        def pol(n_remaining: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
            n_rem = torch.as_tensor(n_remaining).reshape(-1)
            idx = torch.zeros(x.shape[0], dtype=torch.long)
            for n in torch.unique(n_rem).tolist():
                if n > n_max or n < 0:
                    raise ValueError(f"DP policy: n_remaining {n} outside [0, {n_max}]")
                if n == 0:
                    continue
                sel = n_rem == n
                idx[sel] = self.q_values(int(n), x[sel]).argmax(-1)
            return acts.to(x.dtype)[idx]

        return pol

    # --- evaluation sets -----------------------------------------------------------------------
    def on_set(self, evalset, n: int | None = None) -> np.ndarray:
        """``V_n`` (default ``n = N``) on an evaluation set, in its axis order
        (``evalset.reshape``: ``[len(axes[0]), len(axes[1]), ...]`` for a grid, ``[S]`` for a
        sample)."""
        return evalset.reshape(self.value(self.n_steps if n is None else n, evalset.starts))

    def mean_on(self, evalset, n: int | None = None) -> float:
        """Mean of ``V_n`` (default ``n = N``) over an evaluation set's states."""
        return float(self.value(self.n_steps if n is None else n, evalset.starts).mean())

    def _named(self, name: str):
        return self._need_system().eval_set(name)

    def grid_mean(self, name: str, n: int | None = None) -> float:
        """Mean of ``V_n`` over the system's evaluation set ``name`` (:meth:`mean_on`).

        A convenience for scripts and the tests (tests/test_dp.py pins the paper's grid means
        with it); pirl's jobs call :meth:`mean_on` with the set they resolved."""
        return self.mean_on(self._named(name), n)

    def grid_values(self, name: str, n: int | None = None) -> np.ndarray:
        """``V_n`` on the system's 2-D evaluation grid ``name`` in image order
        ``[len(x2), len(x1)]`` (the layout of the former ``montecarlo.to_grid``; prefer
        :meth:`on_set`, in axis order)."""
        es = self._named(name)
        v = self.on_set(es, n)
        if es.kind != "grid" or v.ndim != 2:
            raise ValueError(f"grid_values needs a 2-D grid; {name!r} is not one (use on_set)")
        return v.T
