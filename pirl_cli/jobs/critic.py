"""A trained critic loaded from a checkpoint: per member its value estimate and greedy policy,
and the ensemble of the K members, for either algorithm family.

- DQN-PIRL (:class:`DQNCritic`): ``Q([h, x], a)`` over the finite action set; the value is
  ``max_a Q``, the policy greedy; the ensemble's policy is greedy on the members' mean ``Q``.
- TD3-PIRL (:class:`TD3Critic`): twin critics ``Q_i([h, x, a])`` and an actor ``pi``; the value
  is ``Q([h, x], pi([h, x]))`` (the minimum of the twins, or their mean:
  ``algorithm.value``), the policy the actor; the ensemble's policy is, per control input,
  the median of the members' controls ``pi_k(s)`` (:data:`ENSEMBLE_RANK`, ``median``: no critic
  forward), or with ``ensemble_rank = "q1"`` the member control with the highest mean ``Q_1``
  over the members (the twin each actor ascends; K^2 critic forwards, the default of issue 22
  until the median matched it, README "Evaluation speed"), ``"value"`` the highest mean value
  (the rule before issue 22: twice those forwards), ``"medoid"`` the most central member
  control (the rules: :mod:`pirl_cli.jobs.ensemble_rules`). With ``td3_policy = "greedy"``
  (``algorithm.policy``) a member's control is not its actor's but the best of it and the
  target grid for the member's value, and the value is the critic's at that control.

The common interface: ``value(h, x) [K, B]``, ``actions(h, x) [K, B, m]``, the ensemble's
``ensemble_actions(h, x) [B, m]`` and ``ensemble_q_value(h, x) [B]`` (the members' mean Q at
those controls), ``policy(k)`` / ``policy("ensemble")``.

Depends on storage, config, systems and model only (not on the trainer), so evaluation,
Monte Carlo and comparison can read checkpoints without pulling in training code.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from omegaconf import DictConfig

from pirl_cli.config import ConfigError, grid_levels, with_defaults
from pirl_cli.errors import one_line
from pirl_cli.jobs.ensemble_rules import (
    ENSEMBLE_RANK,
    VOTES,
    greedy_controls,
    td3_policy_setting,
    vote,
)
from pirl_cli.learn.controls import control_grid
from pirl_cli.learn.inputs import run_input_map
from pirl_cli.learn.layout import padded_outputs
from pirl_cli.learn.model import EnsembleMLP, theta_from_weights
from pirl_cli.storage import (
    CHECKPOINT_FORMAT,
    READABLE_VERSIONS,
    StorageError,
    open_pirl_file,
    read_config,
    read_tree,
)
from pirl_cli.systems.base import System
from pirl_cli.systems.build import build_system
from pirl_cli.truth.montecarlo import CHUNK, MIN_CHUNK, Policy


def _inputs(h, x: torch.Tensor, dtype: torch.dtype) -> torch.Tensor:
    x = x.to(dtype)
    h = torch.as_tensor(h, dtype=dtype).expand(x.shape[0])
    return torch.cat((h[:, None], x), dim=-1)


class Critic:
    """The K members of one checkpoint (use :meth:`load`)."""

    # rows per Monte Carlo block for the ensemble's policy (None: the simulation's default)
    ENSEMBLE_BLOCK_ROWS: int | None = None

    def __init__(self, cfg: DictConfig, system: System, seeds: list[int],
                 episodes: np.ndarray, path: Path):
        self.cfg, self.system = cfg, system
        self.seeds, self.episodes, self.path = seeds, episodes, path

    @property
    def K(self) -> int:
        return len(self.seeds)

    @property
    def dtype(self) -> torch.dtype:
        return getattr(torch, str(self.cfg.dtype))

    @property
    def family(self) -> str:
        return str(self.cfg.algorithm.family)

    @classmethod
    def load(cls, path: str | Path) -> Critic:
        """The critic of a checkpoint (format version 1 or 2); StorageError, one line, for a
        missing, foreign, incomplete or inconsistent file."""
        path = Path(path)
        with open_pirl_file(path, CHECKPOINT_FORMAT, READABLE_VERSIONS) as f:
            cfg = read_config(f)
            try:  # keys added since the checkpoint was saved take their defaults
                cfg = with_defaults(cfg)
            except Exception as exc:  # a saved value of the wrong type
                raise StorageError(f"{path}: its config does not match the schema "
                                   f"({one_line(exc)})") from None
            try:
                seeds = [int(s) for s in np.asarray(f.attrs["seeds"]).ravel()]
                weights = read_tree(f["weights"])
                actor = read_tree(f["actor"]) if "actor" in f else None
                episodes = np.asarray(f["episodes"][()])
            except (KeyError, ValueError, TypeError) as exc:
                raise StorageError(f"{path}: checkpoint is incomplete ({exc})") from None
        try:
            system = build_system(cfg.system)
        except ConfigError as exc:
            raise StorageError(f"{path}: {exc}") from None
        family = str(cfg.algorithm.family)
        try:
            if episodes.shape != (len(seeds),):
                raise ValueError(f"episodes has shape {episodes.shape} for {len(seeds)} seeds")
            if family == "td3":
                if actor is None:
                    raise KeyError("actor")
                return TD3Critic(cfg, system, seeds, episodes, path, weights, actor)
            return DQNCritic(cfg, system, seeds, episodes, path, weights)
        except (KeyError, ValueError, TypeError, AttributeError, RuntimeError) as exc:
            raise StorageError(f"{path}: weights do not match the saved network/system config "
                               f"({one_line(exc)})") from None

    # the interface (see the module docstring)
    def value(self, h, x: torch.Tensor) -> torch.Tensor:
        raise NotImplementedError

    def actions(self, h, x: torch.Tensor) -> torch.Tensor:
        raise NotImplementedError

    def ensemble_actions(self, h, x: torch.Tensor) -> torch.Tensor:
        raise NotImplementedError

    def ensemble_q_value(self, h, x: torch.Tensor) -> torch.Tensor:
        raise NotImplementedError

    def policy(self, member: int | str, forward: str = "fast") -> Policy:
        """Member ``k``'s policy, or the ensemble's (``"ensemble"``), as
        ``(n_remaining [B], x [B, n]) -> u [B, m]``; ``forward`` (:data:`FORWARDS`): the
        network's inference form (``fast``, :func:`pirl_cli.learn.activations.tanh_inplace`) or the
        training forward (``exact``)."""
        dt, dtype, fast = self.system.dt, self.dtype, _fast(forward)

        def pol(n_remaining: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
            h = n_remaining.to(dtype) * dt  # as the trainer computes the network input
            with torch.no_grad():
                if member == "ensemble":
                    return self._ensemble_actions_h(h, x, fast).to(x.dtype)
                return self._actions_h(h, x, member, fast).to(x.dtype)

        if member == "ensemble" and self.ENSEMBLE_BLOCK_ROWS:
            pol.block_rows = self.ENSEMBLE_BLOCK_ROWS  # truth.montecarlo's block size
        return pol

    def members_policy(self, forward: str = "fast"):
        """Every member's policy at once, for :func:`pirl_cli.truth.montecarlo.
        safety_probabilities`: ``(n_remaining [L], x [K, L, n]) -> u [K, L, m]``, row block
        ``k`` member ``k``'s controls at its own rows, through one batched forward of the K
        members (bit for bit :meth:`policy` ``(k)`` on those rows: each member's block of the
        batch is aligned as a standalone batch is, learn/model.py ``aligned``). ``forward``: as
        for :meth:`policy`. ``streams`` (optional, ``LongTensor [J]``): the members whose rows
        ``x [J, L, n]`` holds, in that order (the others have no paths left)."""
        dt, dtype, fast = self.system.dt, self.dtype, _fast(forward)

        def pol(n_remaining: torch.Tensor, x: torch.Tensor,
                streams: torch.Tensor | None = None) -> torch.Tensor:
            h = n_remaining.to(dtype) * dt
            s = torch.cat((h[None, :, None].expand(x.shape[0], -1, 1), x.to(dtype)), dim=-1)
            with torch.no_grad():
                return self._members_actions_s(s, fast, streams).to(x.dtype)

        pol.streams = True  # accepts ``streams`` (truth.montecarlo.safety_probabilities)
        return pol

    def _members_actions_s(self, s: torch.Tensor, fast: bool = False,
                           streams: torch.Tensor | None = None) -> torch.Tensor:
        raise NotImplementedError

    def _actions_h(self, h: torch.Tensor, x: torch.Tensor, member: int,
                   fast: bool = False) -> torch.Tensor:
        raise NotImplementedError

    def _ensemble_actions_h(self, h: torch.Tensor, x: torch.Tensor,
                            fast: bool = False) -> torch.Tensor:
        raise NotImplementedError


# the network forward of the policies that Monte Carlo simulates (evaluate's and montecarlo's
# ``policy_forward``): ``fast`` runs a tanh network on sigmoids (``tanh z = 2 sigmoid(2 z) - 1``
# folded into the weights, learn/model.py ``EnsembleMLP._forward_fast``; the same function up to
# float32 rounding, so a greedy action can differ only where two actions' Q are within ~1e-6:
# README "Evaluation speed"), ``exact`` is the training forward bit for bit
FORWARDS = ("fast", "exact")


def argmax_rows(qt: torch.Tensor) -> torch.Tensor:
    """``qt.argmax(-2)`` for ``qt [..., A, L]`` (ties: the lowest index, as argmax) by ``A - 1``
    elementwise comparisons of rows of length ``L``: torch's argmax over a non-innermost axis
    took 0.7 ms for ``[8, 5, 1024]``, these 0.05 (and ``argmax(-1)`` of the ``[8, 1024, 5]``
    copy 0.08 plus the copy)."""
    best = qt.select(-2, 0).clone()
    idx = torch.zeros(best.shape, dtype=torch.long)
    for a in range(1, qt.shape[-2]):
        row = qt.select(-2, a)
        idx.masked_fill_(row > best, a)
        torch.maximum(best, row, out=best)
    return idx


def _fast(forward: str) -> bool:
    if forward not in FORWARDS:
        raise ValueError(f"policy_forward={forward!r} is unknown; allowed: {', '.join(FORWARDS)}")
    return forward == "fast"


def _model(cfg, system: System, in_dim: int, out_dim: int, members: int,
           control: bool = False) -> EnsembleMLP:
    gens = [torch.Generator().manual_seed(0) for _ in range(members)]
    m = EnsembleMLP(in_dim, list(cfg.network.hidden), out_dim, str(cfg.network.activation),
                    gens, dtype=getattr(torch, str(cfg.dtype)),
                    input_map=run_input_map(cfg, system, float(cfg.tau), control))
    m.requires_grad_(False)
    return m


class DQNCritic(Critic):
    """``Q([h, x], .)`` over the finite action set, per member."""

    # the ensemble's greedy policy runs all K members on each state: blocks of CHUNK // K
    # states keep its K x rows activations as small as a member stream's (K = 8, 3 x 32:
    # 120 ns per member row at 8 x 1024 rows, 147 at 8 x 8192, one thread here; the block
    # size changes no number, tests/test_evaluate_speed.py)
    @property
    def ENSEMBLE_BLOCK_ROWS(self) -> int:  # noqa: N802 (the base class's constant)
        return max(MIN_CHUNK, CHUNK // self.K)

    def __init__(self, cfg, system, seeds, episodes, path, weights: dict):
        super().__init__(cfg, system, seeds, episodes, path)
        self.model = _model(cfg, system, 1 + system.state_dim, system.num_actions, len(seeds))
        with torch.no_grad():
            self.model.theta.copy_(theta_from_weights(weights, self.model))

    def q(self, h, x: torch.Tensor, member: int | None = None) -> torch.Tensor:
        """``Q([h, x], .)``: ``x [B, n]`` -> ``[K, B, A]`` (or ``[B, A]`` for one member)."""
        s = _inputs(h, x, self.model.theta.dtype)
        if member is None:
            return self.model(s.unsqueeze(0).expand(self.K, -1, -1))
        return self.model(s.unsqueeze(0), self.model.theta[member:member + 1])[0]

    def ensemble_q(self, h, x: torch.Tensor) -> torch.Tensor:
        """The members' mean ``Q([h, x], .)``: ``[B, A]``."""
        return self.q(h, x).mean(0)

    def value(self, h, x):
        return self.q(h, x).max(dim=-1).values

    def actions(self, h, x):
        return self.system.actions.to(self.model.theta.dtype)[self.q(h, x).argmax(-1)]

    def ensemble_actions(self, h, x):
        return self.system.actions.to(self.model.theta.dtype)[self.ensemble_q(h, x).argmax(-1)]

    def ensemble_q_value(self, h, x):
        return self.ensemble_q(h, x).max(-1).values

    def _q_h(self, h: torch.Tensor, x: torch.Tensor, theta: torch.Tensor,
             fast: bool = False) -> torch.Tensor:
        return self.model(self._s_h(h, x, theta.shape[0]), theta, fast)

    def _greedy(self, s: torch.Tensor, members: torch.Tensor | None, fast: bool,
                mean: bool = False) -> torch.Tensor:
        """The greedy actions of the members ``members`` (``LongTensor [J]``; None: all) at
        ``s [J, L, 1 + n]``: ``[J, L, m]`` (``mean``: of their mean Q, ``[L, m]``). Ties: the
        lowest index. The fast forward's Q comes actions first (``[J, A, L]``,
        :meth:`EnsembleMLP.forward_fast_t`, through the members' cached inference layers), the
        same numbers, so the same argmax."""
        if fast:
            qt = self.model.forward_fast_t(s, members)
            idx = argmax_rows(qt.mean(0) if mean else qt)
        else:
            q = self.model.forward_members(s, members)
            idx = q.mean(0).argmax(-1) if mean else q.argmax(-1)
        return self.system.actions.to(self.model.theta.dtype)[idx]

    def _s_h(self, h: torch.Tensor, x: torch.Tensor, k: int) -> torch.Tensor:
        return _inputs(h, x, self.model.theta.dtype).unsqueeze(0).expand(k, -1, -1)

    def _actions_h(self, h, x, member, fast=False):
        one = torch.tensor([member], dtype=torch.long)
        return self._greedy(self._s_h(h, x, 1), one, fast)[0]

    def _ensemble_actions_h(self, h, x, fast=False):
        return self._greedy(self._s_h(h, x, self.K), None, fast, mean=True)

    def _members_actions_s(self, s, fast=False, streams=None):
        return self._greedy(s, streams, fast)  # [J, L, m]


class TD3Critic(Critic):
    """Twin critics ``Q_i([h, x, a])`` and an actor ``pi([h, x])`` per member."""

    # the ensemble's policy evaluates K critics at each of the K members' controls: blocks of
    # 2048 rows keep that in the cache (K = 8, beard: 166 ms per 16384 rows against 256 in
    # blocks of 8192); a vote (no critic) runs in the simulation's default blocks
    @property
    def ENSEMBLE_BLOCK_ROWS(self) -> int | None:  # noqa: N802 (the base class's constant)
        return None if self.ensemble_rank in VOTES else 2048

    def __init__(self, cfg, system, seeds, episodes, path, weights: dict, actor: dict):
        super().__init__(cfg, system, seeds, episodes, path)
        K, n, m = len(seeds), system.state_dim, system.control_dim
        self.critic = _model(cfg, system, 1 + n + m, padded_outputs(1), 2 * K, control=True)
        self.actor = _model(cfg, system, 1 + n, padded_outputs(m), K)
        self.m = m
        flat = {}
        for i in range(self.critic.num_layers):
            W = torch.as_tensor(np.asarray(weights[f"layer{i}"]["W"]))
            b = torch.as_tensor(np.asarray(weights[f"layer{i}"]["b"]))
            if W.ndim < 2 or W.shape[:2] != (K, 2):
                raise ValueError(f"critic layer{i} has shape {tuple(W.shape)}, expected "
                                 f"[{K}, 2, ...] (member, twin)")
            flat[f"layer{i}"] = {"W": W.transpose(0, 1).reshape(2 * K, *W.shape[2:]),
                                 "b": b.transpose(0, 1).reshape(2 * K, *b.shape[2:])}
        with torch.no_grad():
            self.critic.theta.copy_(theta_from_weights(flat, self.critic))
            self.actor.theta.copy_(theta_from_weights(actor, self.actor))
        box = system.control_box.to(self.actor.theta.dtype)
        self.centre, self.half = (box[:, 1] + box[:, 0]) / 2, (box[:, 1] - box[:, 0]) / 2
        self.value_of = str(cfg.algorithm.value)
        self.ensemble_rank = ENSEMBLE_RANK
        # each member's control: its actor, or the greedy rule over it and the grid of the
        # box that its targets maximised over (jobs/ensemble_rules.py, algorithm.policy)
        self.td3_policy = td3_policy_setting(None, str(cfg.algorithm.policy))
        self.grid = control_grid(box[:, 0], box[:, 1],
                                 grid_levels(m, cfg.algorithm.target_levels))
        self._first_twins = torch.arange(K)  # the critic's rows 0..K-1: each member's Q_1

    def _controls(self, s: torch.Tensor, members: torch.Tensor | None,
                  fast: bool = False) -> torch.Tensor:
        """The controls of the members ``members`` (``LongTensor [J]``; None: all K) at their
        rows ``s [J, L, 1 + n]``: ``[J, L, m]``, the actor's ``pi(s)`` or, with
        ``td3_policy = greedy``, the best of it and the grid for the member's value."""
        z = self.actor.forward_members(s, members, fast)[..., :self.m]
        a = self.centre + self.half * torch.tanh(z)
        if self.td3_policy == "actor":
            return a
        rows = torch.arange(self.K) if members is None else members
        rows = torch.cat((rows, rows + self.K))  # the critic's rows: each member's twins

        def score(sc: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
            inp = torch.cat((sc, u), -1)
            q = self.critic.forward_members(torch.cat((inp, inp)), rows, fast)[..., 0]
            q = q.view(2, inp.shape[0], -1)
            return q.min(0).values if self.value_of == "min" else q.mean(0)

        return greedy_controls(score, s, a, self.grid)

    def _pi(self, s: torch.Tensor, fast: bool = False) -> torch.Tensor:
        """Every member's control at ``s [B, 1 + n]``: ``[K, B, m]``."""
        return self._controls(s.unsqueeze(0).expand(self.K, -1, -1), None, fast)

    def _q(self, s: torch.Tensor, a: torch.Tensor, fast: bool = False) -> torch.Tensor:
        """Every member's value of controls ``a [K, B, m]`` at ``s [B, 1 + n]``: ``[K, B]``."""
        inp = torch.cat((s.unsqueeze(0).expand(self.K, -1, -1), a), -1)
        q = self.critic(torch.cat((inp, inp)), None, fast)[..., 0].view(2, self.K, -1)
        return q.min(0).values if self.value_of == "min" else q.mean(0)

    def value(self, h, x):
        s = _inputs(h, x, self.actor.theta.dtype)
        return self._q(s, self._pi(s))

    def actions(self, h, x):
        return self._pi(_inputs(h, x, self.actor.theta.dtype))

    def _q1(self, s: torch.Tensor, a: torch.Tensor, fast: bool = False) -> torch.Tensor:
        """Every member's first twin ``Q_1`` (the one its actor ascends) at one control per
        state, ``a [B, m]`` at ``s [B, 1 + n]``: ``[K, B]``."""
        inp = torch.cat((s, a), -1).unsqueeze(0).expand(self.K, -1, -1)
        return self.critic.forward_members(inp, self._first_twins, fast)[..., 0]

    def _scores(self, s: torch.Tensor, pis: torch.Tensor, fast: bool = False) -> torch.Tensor:
        """The ensemble's score of each candidate control ``pis [K(candidate), B, m]`` at
        ``s [B, 1 + n]``: ``[K, B]``, the members' mean ``Q_1`` (``ensemble_rank = "q1"``,
        K^2 forwards) or their mean value (``"value"``: the twins' mean or min, as
        :meth:`value`; 2 K^2 forwards)."""
        if self.ensemble_rank == "q1":
            return torch.stack([self._q1(s, pis[c], fast).mean(0) for c in range(self.K)])
        return torch.stack([self._q(s, pis[c].expand(self.K, -1, -1), fast).mean(0)
                            for c in range(self.K)])

    def _choose(self, s: torch.Tensor, fast: bool = False
                ) -> tuple[torch.Tensor, torch.Tensor | None]:
        """The ensemble's control at ``s`` (the best-scored member control, ties: the lowest
        member; or the actors' :func:`vote`) and the scores: ``[B, m]``, ``[K, B]`` (None for
        a vote)."""
        pis = self._pi(s, fast)  # [K(candidate), B, m]
        if self.ensemble_rank in VOTES:
            return vote(pis, self.half, self.ensemble_rank), None
        scores = self._scores(s, pis, fast)
        u = pis.gather(0, scores.argmax(0)[None, :, None].expand(1, -1, pis.shape[-1]))[0]
        return u, scores

    def ensemble_actions(self, h, x):
        return self._choose(_inputs(h, x, self.actor.theta.dtype))[0]

    def ensemble_q_value(self, h, x):
        """The members' mean value (:meth:`value`'s twins' mean or min) at the ensemble's
        control: the ensemble's estimate of its own policy (for ``"value"`` the best score)."""
        s = _inputs(h, x, self.actor.theta.dtype)
        u, scores = self._choose(s)
        if self.ensemble_rank == "value":
            return scores.max(0).values
        return self._q(s, u.unsqueeze(0).expand(self.K, -1, -1)).mean(0)

    def _s(self, h, x):
        return _inputs(h, x, self.actor.theta.dtype)

    def _actions_h(self, h, x, member, fast=False):
        s = self._s(h, x)
        one = torch.tensor([member], dtype=torch.long)
        return self._controls(s.unsqueeze(0), one, fast)[0]

    def _members_actions_s(self, s, fast=False, streams=None):
        return self._controls(s, streams, fast)

    def _ensemble_actions_h(self, h, x, fast=False):
        return self._choose(self._s(h, x), fast)[0]
