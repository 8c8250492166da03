"""A trained critic loaded from a checkpoint: ``Q([h, x], a)`` per member, its value and policy.

Depends on storage, config, systems and model only (not on the trainer), so evaluation,
Monte Carlo and comparison can read checkpoints without pulling in training code.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from omegaconf import DictConfig

from .config import ConfigError, build_system
from .errors import one_line
from .model import EnsembleMLP, theta_from_weights
from .montecarlo import greedy_policy
from .storage import (
    CHECKPOINT_FORMAT,
    READABLE_VERSIONS,
    StorageError,
    open_pirl_file,
    read_config,
    read_tree,
)
from .systems.base import System


class Critic:
    """The K members' Q-networks of one checkpoint."""

    def __init__(self, cfg: DictConfig, system: System, model: EnsembleMLP, seeds: list[int],
                 episodes: np.ndarray, path: Path):
        self.cfg, self.system, self.model = cfg, system, model
        self.seeds, self.episodes, self.path = seeds, episodes, path

    @property
    def K(self) -> int:
        return self.model.K

    @classmethod
    def load(cls, path: str | Path) -> Critic:
        """The critic of a checkpoint (format version 1 or 2); StorageError, one line, for a
        missing, foreign, incomplete or inconsistent file."""
        path = Path(path)
        with open_pirl_file(path, CHECKPOINT_FORMAT, READABLE_VERSIONS) as f:
            cfg = read_config(f)
            try:
                seeds = [int(s) for s in np.asarray(f.attrs["seeds"]).ravel()]
                weights = read_tree(f["weights"])
                episodes = np.asarray(f["episodes"][()])
            except (KeyError, ValueError, TypeError) as exc:
                raise StorageError(f"{path}: checkpoint is incomplete ({exc})") from None
        try:
            system = build_system(cfg.system)
        except ConfigError as exc:
            raise StorageError(f"{path}: {exc}") from None
        try:
            gens = [torch.Generator().manual_seed(0) for _ in seeds]
            model = EnsembleMLP(1 + system.state_dim, list(cfg.network.hidden),
                                system.num_actions, str(cfg.network.activation), gens,
                                dtype=getattr(torch, str(cfg.dtype)))
            theta = theta_from_weights(weights, model)
            if episodes.shape != (len(seeds),):
                raise ValueError(f"episodes has shape {episodes.shape} for {len(seeds)} seeds")
        except (KeyError, ValueError, TypeError, AttributeError, RuntimeError) as exc:
            raise StorageError(f"{path}: weights do not match the saved network/system config "
                               f"({one_line(exc)})") from None
        with torch.no_grad():
            model.theta.copy_(theta)
        model.requires_grad_(False)
        return cls(cfg, system, model, seeds, episodes, path)

    def q(self, h: torch.Tensor | float, x: torch.Tensor, member: int | None = None
          ) -> torch.Tensor:
        """``Q([h, x], .)``: ``x [B, n]`` -> ``[K, B, A]`` (or ``[B, A]`` for one member)."""
        x = x.to(self.model.theta.dtype)
        h = torch.as_tensor(h, dtype=x.dtype).expand(x.shape[0])
        s = torch.cat((h[:, None], x), dim=-1)
        if member is None:
            return self.model(s.unsqueeze(0).expand(self.K, -1, -1))
        theta = self.model.theta[member:member + 1]
        return self.model(s.unsqueeze(0), theta)[0]

    def value(self, tau: float, x: torch.Tensor) -> torch.Tensor:
        """The critic's safety-probability estimate ``max_a Q([tau, x], a)``: ``[K, B]``."""
        return self.q(tau, x).max(dim=-1).values

    def policy(self, member: int | str):
        """The greedy policy of one member, or with ``member="ensemble"`` the greedy policy of
        the members' mean ``Q`` (:meth:`ensemble_q`), as
        ``(n_remaining [B], x [B, n]) -> u [B, m]``."""
        dt = self.system.dt
        ensemble = member == "ensemble"
        theta = self.model.theta if ensemble else self.model.theta[member:member + 1]

        def q_fn(n_remaining: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
            x = x.to(theta.dtype)
            s = torch.cat(((n_remaining.to(x.dtype) * dt)[:, None], x), dim=-1)
            q = self.model(s.unsqueeze(0).expand(theta.shape[0], -1, -1), theta)
            return q.mean(0) if ensemble else q[0]

        return greedy_policy(self.system, q_fn)

    def ensemble_q(self, h: torch.Tensor | float, x: torch.Tensor) -> torch.Tensor:
        """The members' mean ``Q([h, x], .)``: ``[B, A]`` (its greedy action is the ensemble
        policy's)."""
        return self.q(h, x).mean(0)
