"""Per-member bookkeeping of an ensemble training run: what makes K members K separate runs.

Member ``k`` of ``num_seeds=K`` is the run with seed ``seed + k``; nothing couples the members
but the batched arithmetic. This module holds what every algorithm (DQN-PIRL, and any other on
the same footing) keeps per member besides its networks: episode counters and records, the
partial sums of the episode in progress, the learning-rate schedule, and the rules that keep a
member exact:

- a member that has done its ``episodes`` is *frozen* (:meth:`EnsembleRun.active`): it takes no
  environment step, no replay write, no update and no random draw until a resume asks for more;
- every record of every member is kept (members finish episodes at different global steps, so
  their record counts differ while the run is in progress);
- :meth:`EnsembleRun.member_state` cuts one member's state out of the ensemble's, so that a
  snapshot can hold each member at exactly its own ``E`` episodes.

State trees (nested dicts of tensors, as written to a checkpoint) have the member axis first on
every array; :func:`member_slice` and :func:`stack_members` cut and join them.
"""

from __future__ import annotations

import math

import numpy as np
import torch

LOSS_TERMS = ("data", "pde", "boundary")


class NonFiniteLoss(RuntimeError):
    """A loss term or the weights of a member became NaN or infinite."""


def member_slice(tree: dict, k: int) -> dict:
    """Member ``k`` of a state tree (every array keeps a member axis of length 1)."""
    return {key: member_slice(v, k) if isinstance(v, dict) else v[k:k + 1].clone()
            for key, v in tree.items()}


def stack_members(trees: list[dict]) -> dict:
    """The inverse of :func:`member_slice` over members ``0..K-1``."""
    out = {}
    for key, v in trees[0].items():
        if isinstance(v, dict):
            out[key] = stack_members([t[key] for t in trees])
        else:
            out[key] = torch.cat([torch.as_tensor(t[key]) for t in trees])
    return out


class EnsembleRun:
    """Episode counters and records of K members (see the module docstring).

    Subclasses own the networks and the environment step; they call :meth:`_end_episodes` when
    episodes end and report their state through :meth:`state` / :meth:`load`.
    """

    def __init__(self, K: int, seeds: list[int], lr: float, lr_final: float | None,
                 lr_decay_episodes: int):
        self.K, self.seeds = K, seeds
        self.lr, self.lr_final = float(lr), (None if lr_final is None else float(lr_final))
        self.lr_decay_episodes = int(lr_decay_episodes)
        self.episodes_done = torch.zeros(K, dtype=torch.long)
        self.updates = torch.zeros(K, dtype=torch.long)
        self.steps = torch.zeros(K, dtype=torch.long)  # environment steps taken per member
        self.ep_return = torch.zeros(K, dtype=torch.float64)
        self.ep_length = torch.zeros(K, dtype=torch.long)
        self.ep_loss = torch.zeros(K, len(LOSS_TERMS) + 1, dtype=torch.float64)
        self.ep_updates = torch.zeros(K, dtype=torch.long)
        self.records: list[list[tuple]] = [[] for _ in range(K)]
        self.ended: list[int] = []  # members whose episode ended in the last step

    def _init_from_config(self, cfg, derived: dict) -> list[torch.Generator]:
        """The setup every algorithm shares: members' seeds ``seed + k``, the learning-rate
        schedule, the system, ``lam``, ``mu``, ``N_D``, ``tau``, the dtype; returns one
        generator per member seeded with its seed (the networks' initialisation draws)."""
        a = cfg.algorithm
        K = int(cfg.num_seeds)
        EnsembleRun.__init__(self, K, [int(cfg.seed) + k for k in range(K)], a.lr, a.lr_final,
                             a.lr_decay_episodes)
        self.cfg = cfg
        self.system = derived["system"]
        self.lam = float(derived["lam"])
        self.mu = float(cfg.mu)
        self.N_D = derived["n_tau_D"]
        self.tau = float(cfg.tau)
        self.dtype = getattr(torch, cfg.dtype)
        return [torch.Generator().manual_seed(s) for s in self.seeds]

    @property
    def global_step(self) -> int:
        """Steps of the run so far: those of the member that has taken the most."""
        return int(self.steps.max())

    def active(self, episodes: int) -> torch.Tensor:
        """``[K]``: the members that still have episodes to do (the others are frozen)."""
        return self.episodes_done < episodes

    def lr_now(self) -> torch.Tensor | float:
        """Cosine learning-rate schedule from ``lr`` to ``lr_final`` over the first
        ``lr_decay_episodes`` of each member's own episodes, then constant (``lr_final: null``
        keeps ``lr`` constant). It does not depend on the run's planned length, so a run
        extended by a resume follows the same schedule as one planned that long."""
        if self.lr_final is None:
            return self.lr
        frac = (self.episodes_done.double() / self.lr_decay_episodes).clamp(0.0, 1.0)
        return self.lr_final + (self.lr - self.lr_final) * 0.5 * (1.0 + torch.cos(math.pi * frac))

    def _set_lr(self) -> None:
        """Hand :meth:`lr_now` to the optimiser (subclasses)."""

    def _end_episodes(self, ended: torch.Tensor, safe_end: torch.Tensor,
                      epsilon: torch.Tensor) -> None:
        """Record the episodes of the members in ``ended [K]`` and reset their partial sums.

        A record is ``(return, safe, length, epsilon, loss_data, loss_pde, loss_boundary,
        loss_total, updates)`` (:data:`pirl_cli.storage.METRIC_COLUMNS`); the losses are the
        means over the episode's updates of the raw terms and of the weighted total (NaN
        without updates).
        """
        ks = torch.nonzero(ended).flatten().tolist()
        for k in ks:
            nu = int(self.ep_updates[k])
            losses = (self.ep_loss[k] / nu).tolist() if nu else [math.nan] * 4
            if nu and not all(math.isfinite(v) for v in losses):
                raise NonFiniteLoss(self._non_finite_message(k, losses))
            self.records[k].append((float(self.ep_return[k]), float(safe_end[k]),
                                    int(self.ep_length[k]), float(epsilon[k]), *losses, nu))
            self.episodes_done[k] += 1
        self.ep_return[ended] = 0.0
        self.ep_length[ended] = 0
        self.ep_loss[ended] = 0.0
        self.ep_updates[ended] = 0
        self.ended.extend(ks)
        if ks:
            self._set_lr()

    def _non_finite_message(self, k: int, losses: list[float]) -> str:
        names = (*LOSS_TERMS, "total")
        bad = next((t for t, v in zip(names, losses, strict=True) if not math.isfinite(v)),
                   None)
        what = f"loss term {bad!r}" if bad else "the weights"
        return (f"{what} became non-finite in episode {int(self.episodes_done[k]) + 1} of "
                f"member {k} (seed {self.seeds[k]})")

    def check_finite(self, params: list[torch.Tensor]) -> None:
        """Raise :class:`NonFiniteLoss` naming the first member whose parameters (or running
        episode losses) are not finite: nothing non-finite is ever written to a checkpoint."""
        bad = ~torch.isfinite(self.ep_loss).all(-1)
        for p in params:
            bad |= ~torch.isfinite(p.detach().reshape(self.K, -1)).all(-1)
        if bool(bad.any()):
            k = int(torch.nonzero(bad)[0])
            nu = max(int(self.ep_updates[k]), 1)
            raise NonFiniteLoss(self._non_finite_message(k, (self.ep_loss[k] / nu).tolist()))

    def take_ended(self) -> list[int]:
        """The members whose episode ended since the last call."""
        ended, self.ended = self.ended, []
        return ended

    # --- state -------------------------------------------------------------------------------
    def counters(self) -> dict:
        return {"episodes_done": self.episodes_done, "updates": self.updates,
                "steps": self.steps, "ep_return": self.ep_return, "ep_length": self.ep_length,
                "ep_loss": self.ep_loss, "ep_updates": self.ep_updates}

    def load_counters(self, c: dict) -> None:
        for key, cur in self.counters().items():
            val = torch.as_tensor(np.asarray(c[key])).to(cur.dtype)
            if val.shape != cur.shape:
                raise ValueError(f"counters.{key} has shape {tuple(val.shape)}, expected "
                                 f"{tuple(cur.shape)}")
            setattr(self, key, val.clone())
        self._set_lr()

    def state(self) -> dict:
        """The whole training state as a tree with the member axis first (subclasses)."""
        raise NotImplementedError

    def member_state(self, k: int) -> tuple[dict, list[tuple]]:
        """Member ``k``'s state tree (member axis of length 1) and its records, copied."""
        return member_slice(self.state(), k), list(self.records[k])

