"""The typed settings a training run reads from its config, once (issue 21).

The config is composed by Hydra against the schema of :mod:`pirl_cli.config` (whose dataclasses
hold every default), checked by :func:`pirl_cli.config.validate_train`, and then read here into
one frozen dataclass per algorithm family: :class:`DQNSettings` (DQN-PIRL,
:mod:`pirl_cli.learn.dqn`)
and :class:`TD3Settings` (TD3-PIRL, :mod:`pirl_cli.learn.td3`), both extending :class:`RunSettings`
(what every ensemble run shares, :mod:`pirl_cli.learn.ensemble`). The trainers take these settings,
never the config: no default lives here and no trainer reads a config key.

    settings = train_settings(cfg)          # ConfigError (one line) on a bad config
    trainer = trainer_class(settings)(settings)
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from pirl_cli.systems.base import System


@dataclass(frozen=True)
class RunSettings:
    """What every algorithm's ensemble run reads (:class:`pirl_cli.learn.ensemble.EnsembleRun`)."""

    system: System
    seeds: tuple[int, ...]  # member k: seed + k
    dtype: torch.dtype
    tau: float  # the outlook horizon (the PDE's time domain [0, tau])
    data_steps: int  # N_D = tau_D / dt: the steps of an episode
    lam: float  # the PDE-loss weight (the paper's value for tau_D resolved)
    mu: float  # the boundary-loss weight
    hidden: tuple[int, ...]
    activation: str
    normalize_inputs: bool
    periodic_inputs: bool  # the system's periodic coordinates as (cos, sin) (issue 20)
    lr: float
    lr_final: float | None  # None: a constant learning rate
    lr_decay_episodes: int
    eta: float  # the target networks' soft-update factor
    replay_capacity: int
    batch_data: int  # |S_D|
    batch_pde: int  # |S_P|
    batch_boundary: int  # |S_B|
    learning_starts: int
    eps_start: float
    eps_decay: float
    eps_min: float
    boundary_eps: float
    boundary_lateral: float
    shaped_reward: bool  # algorithm.reward == "shaped" (DQN-PIRL only)
    shaping_c: float
    # the bootstrapped value of the TD and Bellman targets (DQN: max_a' Qhat(s', a'); TD3: its
    # target value) clipped to [0, 1]
    clip_targets: bool

    @property
    def num_members(self) -> int:
        return len(self.seeds)

    def input_map(self, control: bool = False):
        """The networks' input map (``network.normalize_inputs``, ``network.periodic_inputs``),
        or None (:func:`pirl_cli.learn.inputs.input_map_for`)."""
        from pirl_cli.learn.inputs import input_map_for

        return input_map_for(self.system, self.tau, control, self.normalize_inputs,
                             self.periodic_inputs)


@dataclass(frozen=True)
class DQNSettings(RunSettings):
    """DQN-PIRL over the system's finite action set."""

    boundary_all_actions: bool  # algorithm.boundary_actions == "all" (else greedy: Q(s, a*))
    double_q: bool
    # the physics term (docs/design.md §9.4): pde (the paper's) | bellman | both
    physics: str
    bellman_weight: float  # the Bellman term's weight (lam stays the PDE's)
    batch_bellman: int  # its collocation points per step (each with every action)
    bellman_rule: str  # gauss_hermite | cubature3 | cubature5 (pirl_cli.learn.bellman)
    bellman_nodes: int  # Gauss nodes across dC's nearest face (and per axis along it)
    bellman_network: str  # the Q' of its targets: target | online
    # where the physics terms are imposed and how much (pirl_cli.learn.collocation, issue 20)
    collocation: str = "uniform"  # uniform | lhs | replay | boundary
    collocation_jitter: float = 0.05  # replay: std, a fraction of omega_P's width
    collocation_band_fraction: float = 0.5  # boundary: the band's share of the points
    collocation_band_steps: float = 3.0  # boundary: k, the band's reach in steps
    collocation_band_candidates: int = 16  # boundary: candidates per band point
    weight_schedule: str = "constant"  # constant | sigmoid (the physics weights)
    weight_schedule_center: float = 5000.0  # sigmoid: c, in updates
    weight_schedule_width: float = 1000.0  # sigmoid: w, in updates


@dataclass(frozen=True)
class TD3Settings(RunSettings):
    """TD3-PIRL over the system's control box."""

    actor_lr: float
    policy_delay: int
    explore_noise: float  # fractions of the box's half-width
    target_noise: float
    target_noise_clip: float
    # the TD and Bellman targets' twins: beta min + (1 - beta) mean (algorithm.target_q: min is
    # beta = 1, mean beta = 0, blend beta = target_q_blend)
    target_min_weight: float
    target_levels: int  # levels per input of the grid of target_max / pde_action (0: none)
    target_max_grid: bool  # algorithm.target_max == "grid" (else the target actor's a')
    pde_grid: bool  # algorithm.pde_action == "grid" (else the PDE at pi(s))
    presquash_penalty: float
    presquash_max: float
    actor_greedy: float  # kappa of the actor's pull toward the grid's best control (0: none)
    actor_bellman_states: bool  # the actor's loss also at the Bellman points (h up to tau)
    # the physics term (as DQNSettings'): pde | bellman | both; the Bellman term at points
    # (n dt, x) with a control drawn uniformly from the box, V' the target value (target_max)
    physics: str
    bellman_weight: float
    batch_bellman: int
    bellman_rule: str
    bellman_nodes: int
    bellman_network: str
