"""The structured-config schema, validation with one-line messages, and composition helpers.

The schema (registered in Hydra's ConfigStore as ``pirl_schema``) checks types when Hydra
composes ``conf/config.yaml``; :func:`validate_train` checks values (ranges, horizons that are
whole numbers of ``dt`` steps, a system that can be built and passes its checks:
:func:`pirl_cli.systems.build.build_system`) and raises :class:`ConfigError` whose message
names the key, the bad value and what is allowed.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import torch
from hydra.core.config_store import ConfigStore
from omegaconf import DictConfig, OmegaConf

from pirl_cli.errors import ConfigError  # noqa: F401  (defined there, used here)
from pirl_cli.learn.settings import DQNSettings, TD3Settings
from pirl_cli.systems.build import build_system


# The schema of conf/config.yaml, and the one place of every default. A default is what a key
# meant before it existed (a checkpoint saved without it is read with it, :func:`with_defaults`),
# mostly the paper's setting; the presets in conf/ set only what differs (conf/algorithm/pirl.yaml:
# the tuned default; pirl_paper.yaml: the paper's).
@dataclass
class NetworkConfig:
    """The networks: ``[h, x]`` (TD3's critics: ``[h, x, a]``) -> Q (or the actor's control)."""

    hidden: list[int] = field(default_factory=lambda: [32, 32, 32])  # the paper: 3 x 32
    activation: str = "tanh"  # tanh | sin | softplus (needs a second derivative: the PDE loss)
    # true: map [0, tau] x omega_P (and the control box) onto [-1, 1] per input, folded into
    # the first layer (pirl_cli.learn.inputs.InputMap)
    normalize_inputs: bool = False
    # true: the system's periodic coordinates (dubins' heading) enter as (cos, sin), so that
    # -pi and pi are one input (pirl_cli.learn.inputs, issue 20 item 2); false: as they are (what
    # a saved config without the key meant); conf/experiment/dubins*.yaml set it
    periodic_inputs: bool = False


@dataclass
class AlgorithmConfig:
    """Every algorithm's keys (DQN-PIRL and TD3-PIRL; :mod:`pirl_cli.learn.settings` reads each
    family's typed settings from them)."""

    name: str = "pirl"
    lam: float | None = None  # the PDE-loss weight; null: the paper's value for tau_D
    mu: float = 1.0  # the boundary-loss weight
    reward: str = "sparse"  # sparse | shaped (DQN: r + shaping_c phi(x), System.shaping)
    shaping_c: float = 0.05
    lr: float = 1e-3
    lr_final: float | None = None  # cosine decay of lr to lr_final (null: constant)
    lr_decay_episodes: int = 5000  # ... over a member's first lr_decay_episodes, then constant
    eta: float = 1e-3  # the target networks' soft update
    replay_capacity: int = 10000
    batch_data: int = 64  # |S_D|
    batch_pde: int = 64  # |S_P|
    batch_boundary: int = 64  # |S_B| (boundary_lateral of it on the lateral boundary)
    learning_starts: int = 64  # updates start once a member's replay holds this many
    eps_start: float = 1.0
    eps_decay: float = 2e-4  # epsilon <- max(eps_min, epsilon (1 - eps_decay)) every step
    eps_min: float = 0.01
    boundary_eps: float = 0.0  # eps of l_eps; 0: the indicator 1[x in C] (the paper's)
    boundary_lateral: float = 0.5  # the fraction of S_B on the lateral boundary dC
    # DQN: the boundary conditions on Q(s, a*) only (greedy, the paper's) or on every action
    # (all: exact for the discrete chain); TD3 always imposes them on sampled actions
    boundary_actions: str = "greedy"
    double_q: bool = False  # DQN: the double-DQN target r + Qhat(s', argmax_a Q(s', a))
    # the bootstrapped value (DQN: max_a' Qhat(s', a'); td3: its target value) of the TD and
    # Bellman targets clipped to [0, 1], the range of a probability (Q* is a fixed point of
    # the clipped operator too)
    clip_targets: bool = False
    # the physics term (docs/design.md §9.4, pirl_cli.learn.bellman): pde (the paper's
    # PDE residual, weight lam) | bellman (the chain's model-based Bellman residual, weight
    # bellman_weight) | both
    physics: str = "pde"
    bellman_weight: float = 1.0  # the Bellman term's weight
    batch_bellman: int = 32  # its collocation points (n dt, x) per step, each on every action
    # its quadrature along dC's nearest face (w - 1 noise directions): gauss_hermite
    # (bellman_nodes per axis) | cubature3 (2(w-1) nodes) | cubature5 (2(w-1)^2 + 1 nodes);
    # across the face the truncated-normal Gauss rule of bellman_nodes nodes (learn/bellman.py)
    bellman_rule: str = "gauss_hermite"
    bellman_nodes: int = 5
    bellman_network: str = "target"  # the Q' of its targets: target (network) | online
    # DQN: where the physics terms (PDE and Bellman) are imposed (pirl_cli.learn.collocation,
    # issue 20 item 3): uniform (the paper's) | lhs (Latin hypercube) | replay (replay states
    # plus jitter) | boundary (a band within collocation_band_steps steps' reach of dC / dT)
    collocation: str = "uniform"
    collocation_jitter: float = 0.05  # replay: jitter std, a fraction of omega_P's width
    collocation_band_fraction: float = 0.5  # boundary: the band's share (the rest uniform)
    collocation_band_steps: float = 3.0  # boundary: k of the band min(d_C, -d_T) <= k r(x)
    collocation_band_candidates: int = 16  # boundary: uniform candidates per band point
    # DQN: the physics weights (lam, bellman_weight) constant, or times the sigmoid ramp
    # 1 / (1 + exp(-(t - center) / width)) in the member's update count t
    weight_schedule: str = "constant"
    weight_schedule_center: float = 5000.0
    weight_schedule_width: float = 1000.0
    family: str = "dqn"  # dqn (DQN-PIRL, finite actions) | td3 (TD3-PIRL, the control box)
    actor_lr: float = 1e-3  # td3: the actor's learning rate (the same cosine schedule)
    policy_delay: int = 2  # td3: critic updates per actor and target update
    explore_noise: float = 0.2  # td3: exploration std, a fraction of the box's half-width
    target_noise: float = 0.2  # td3: target-policy smoothing std (fraction of half-width)
    target_noise_clip: float = 0.5  # td3: its clip (fraction of half-width)
    value: str = "min"  # td3: the value Q(s, pi(s)) of the twins' min or mean (evaluation)
    target_q: str = "min"  # td3: the TD target's Qhat(s', a') of the twins: min (TD3), mean or
    # blend: target_q_blend min + (1 - target_q_blend) mean (WD3's weighted target, He & Hou 2020)
    target_q_blend: float = 0.5  # td3, target_q=blend: the min's weight beta in [0, 1]
    # td3: the TD target's a': the smoothed target actor's (actor, TD3) or the best of it and a
    # grid of target_levels per control input (grid: max over the box, QT-Opt-style, issue 23)
    target_max: str = "actor"
    # td3, target_max/pde_action=grid: grid levels per control input; null: about 11 grid
    # actions whatever the control dimension m (grid_levels: 11, 3 x 3, then 2^m)
    target_levels: int | None = None
    # td3: the control a* of the PDE residual: the actor's pi(s) (actor) or the best of it and
    # the grid for the member's online Q_1 (grid: the HJB sup over the box, issue 23)
    pde_action: str = "actor"
    presquash_penalty: float = 0.0  # td3: beta of the actor's penalty beta relu(|z| - z_max)^2
    presquash_max: float = 3.0  # td3: z_max (the pre-squash output's free range)
    # td3: kappa of the actor's greedy pull kappa 1[Q_1(s, a_g) > Q_1(s, pi(s))] |(pi(s) -
    # a_g) / r|^2 toward the grid's best control a_g (target_max=grid's grid; 0: none)
    actor_greedy: float = 0.0
    # td3: the states of the actor's loss: the replay sample S_D (data; its h <= tau_D) or S_D
    # and this step's Bellman points (n dt, x) in C with n >= 1 (data_bellman: h up to tau)
    actor_states: str = "data"
    # td3: each member's control at evaluation: its actor's pi(s) (actor) or the best of pi(s)
    # and the grid of target_levels for its value (greedy: the policy that target_max=grid's
    # targets value; jobs/ensemble_rules.py). Evaluation only; evaluate's td3_policy overrides
    policy: str = "actor"


@dataclass
class PirlConfig:
    """A training run (conf/config.yaml; its comments say what each key does)."""

    system: Any = None
    network: NetworkConfig = field(default_factory=NetworkConfig)
    algorithm: AlgorithmConfig = field(default_factory=AlgorithmConfig)
    tau: float = 2.0
    tau_D: float = 2.0
    lam: float | None = None
    mu: float = 1.0
    episodes: int = 5000
    seed: int = 0
    num_seeds: int = 1
    device: str = "cpu"
    dtype: str = "float32"
    threads: int = 1
    # null: a progress bar only on a terminal; true: always (plain lines elsewhere); false: never
    progress: bool | None = None
    checkpoint_every: int = 500
    snapshots: list[int] = field(default_factory=list)
    resume: str | None = None
    # true: a run directory holding another run's results is emptied first (issue 22 item 1)
    overwrite: bool = False
    # none | tensorboard (live curves of every metrics column, the run dir as logdir; issue 22)
    logger: str = "none"


def register_schema() -> None:
    ConfigStore.instance().store(name="pirl_schema", node=PirlConfig)


register_schema()

# The paper's lambda for each data horizon (docs/design.md §3); between the tabulated horizons we
# interpolate linearly, outside them we clamp (documented in the README).
PAPER_LAMBDA = ((1.0, 3e-3), (1.5, 5e-3), (2.0, 1e-2))


def paper_lambda(tau_D: float) -> float:
    xs = [t for t, _ in PAPER_LAMBDA]
    ys = [v for _, v in PAPER_LAMBDA]
    if tau_D <= xs[0]:
        return ys[0]
    if tau_D >= xs[-1]:
        return ys[-1]
    for (x0, y0), (x1, y1) in zip(PAPER_LAMBDA[:-1], PAPER_LAMBDA[1:], strict=True):
        if x0 <= tau_D <= x1:
            return y0 + (y1 - y0) * (tau_D - x0) / (x1 - x0)
    raise AssertionError("unreachable")


def _need(cond: bool, key: str, value: Any, allowed: str) -> None:
    if not cond:
        raise ConfigError(f"{key}={value!r} is invalid: {allowed}")


GRID_ACTIONS = 11  # algorithm.target_levels=null: about this many grid actions


def grid_levels(m: int, levels: int | None) -> int:
    """TD3's grid levels per control input (``algorithm.target_levels``): ``levels`` as given,
    or for ``None`` the most levels ``L >= 2`` with ``L^m <= 11`` (11 on one input, 3 x 3 on
    two, ``2^m`` beyond): the grid's cost, ``L^m + 1`` target rows per sample, stays that of
    the 1-D grid whatever ``m``, which keeps the 2-D planar affordable (121 + 1 rows at 11
    levels)."""
    if levels is not None:
        return int(levels)
    L = 2
    while (L + 1) ** m <= GRID_ACTIONS:
        L += 1
    return L


def whole_steps(value: float, dt: float, key: str) -> int:
    """``value / dt`` as an integer, or a ConfigError saying how to fix ``key``."""
    n = round(value / dt)
    if not math.isclose(n * dt, value, rel_tol=1e-9, abs_tol=1e-12):
        raise ConfigError(
            f"{key}={value!r} is not a whole number of steps of dt={dt}; "
            f"use a multiple of dt such as {key}={max(n, 1) * dt:g}"
        )
    return int(n)


def validate_train(cfg: DictConfig, system=None) -> dict:
    """Check a training config (a ConfigError, one line, naming the key); return the values it
    derives: ``{"system", "n_tau", "n_tau_D", "lam"}`` (``system``, when given, replaces
    ``cfg.system``). The trainers take :func:`train_settings`, the typed
    reading of the same config; this dict serves the callers that need only these values."""
    if system is None:
        system = build_system(cfg.system)
    _need(cfg.tau > 0, "tau", cfg.tau, "the outlook horizon must be > 0")
    _need(cfg.tau_D > 0, "tau_D", cfg.tau_D, "the data horizon must be > 0")
    _need(cfg.tau_D <= cfg.tau + 1e-12, "tau_D", cfg.tau_D,
          f"the data horizon must be <= tau={cfg.tau}")
    n_tau = whole_steps(cfg.tau, system.dt, "tau")
    n_tau_D = whole_steps(cfg.tau_D, system.dt, "tau_D")
    lam = paper_lambda(cfg.tau_D) if cfg.lam is None else float(cfg.lam)
    _need(lam >= 0 and math.isfinite(lam), "lam", cfg.lam, "the PDE-loss weight must be >= 0")
    _need(cfg.mu >= 0 and math.isfinite(cfg.mu), "mu", cfg.mu,
          "the boundary-loss weight must be >= 0")
    _need(cfg.episodes >= 1, "episodes", cfg.episodes, "need a positive integer")
    _need(cfg.num_seeds >= 1, "num_seeds", cfg.num_seeds, "need a positive integer")
    _need(cfg.threads >= 1, "threads", cfg.threads, "need a positive integer")
    _need(cfg.checkpoint_every >= 1, "checkpoint_every", cfg.checkpoint_every,
          "need a positive integer")
    _need(all(e >= 1 for e in cfg.snapshots), "snapshots", list(cfg.snapshots),
          "need a list of positive episode counts")
    _need(cfg.device == "cpu", "device", cfg.device,
          "only cpu is supported (the tiny networks of the paper run fastest there)")
    _need(cfg.dtype in ("float32", "float64"), "dtype", cfg.dtype, "use float32 or float64")
    a = cfg.algorithm
    _need(a.reward in ("sparse", "shaped"), "algorithm.reward", a.reward, "use sparse or shaped")
    if a.reward == "shaped":  # reward shaping needs a safe set to shape on (not reach-avoid)
        from pirl_cli.learn.problem import check_shaping

        check_shaping(system)
    _need(a.lr > 0, "algorithm.lr", a.lr, "the learning rate must be > 0")
    _need(a.lr_decay_episodes >= 1, "algorithm.lr_decay_episodes", a.lr_decay_episodes,
          "need a positive integer")
    _need(a.lr_final is None or 0 <= a.lr_final <= a.lr, "algorithm.lr_final", a.lr_final,
          f"need null (constant lr) or 0 <= lr_final <= algorithm.lr={a.lr}")
    _need(0 < a.eta <= 1, "algorithm.eta", a.eta, "the soft-update factor must be in (0, 1]")
    for key in ("replay_capacity", "batch_data", "batch_pde", "learning_starts"):
        _need(a[key] >= 1, f"algorithm.{key}", a[key], "need a positive integer")
    _need(a.batch_boundary >= 2, "algorithm.batch_boundary", a.batch_boundary,
          "need an integer >= 2 (terminal and lateral points)")
    _need(0 <= a.boundary_lateral <= 1, "algorithm.boundary_lateral", a.boundary_lateral,
          "need a fraction in [0, 1] of S_B on the lateral boundary")
    _need(a.boundary_actions in ("greedy", "all"), "algorithm.boundary_actions",
          a.boundary_actions, "use greedy (the paper: Q(s, a*) only) or all (every action)")
    _need(a.family in ("dqn", "td3"), "algorithm.family", a.family,
          "use dqn (finite actions) or td3 (an actor over the control box)")
    _need(a.physics in ("pde", "bellman", "both"), "algorithm.physics", a.physics,
          "use pde (the PDE residual), bellman (the chain's Bellman residual) or both")
    if a.physics != "pde":
        _need(a.bellman_weight >= 0 and math.isfinite(a.bellman_weight),
              "algorithm.bellman_weight", a.bellman_weight, "the weight must be >= 0")
        _need(a.batch_bellman >= 1, "algorithm.batch_bellman", a.batch_bellman,
              "need a positive integer")
        _need(a.bellman_rule in ("gauss_hermite", "cubature3", "cubature5"),
              "algorithm.bellman_rule", a.bellman_rule,
              "use gauss_hermite, cubature3 (degree 3) or cubature5 (degree 5)")
        _need(1 <= a.bellman_nodes <= 16, "algorithm.bellman_nodes", a.bellman_nodes,
              "need an integer in 1..16 (Gauss nodes per noise axis)")
        _need(a.bellman_network in ("target", "online"), "algorithm.bellman_network",
              a.bellman_network, "use target (the target network) or online")
    _need(a.collocation in ("uniform", "lhs", "replay", "boundary"), "algorithm.collocation",
          a.collocation, "use uniform, lhs, replay or boundary")
    _need(a.weight_schedule in ("constant", "sigmoid"), "algorithm.weight_schedule",
          a.weight_schedule, "use constant or sigmoid")
    if a.family == "td3":
        _need(a.collocation == "uniform", "algorithm.collocation", a.collocation,
              "td3 samples its collocation points uniformly only (use uniform)")
        _need(a.weight_schedule == "constant", "algorithm.weight_schedule", a.weight_schedule,
              "td3 keeps its physics weight constant (use constant)")
    if a.collocation == "replay":
        _need(a.collocation_jitter >= 0 and math.isfinite(a.collocation_jitter),
              "algorithm.collocation_jitter", a.collocation_jitter,
              "need >= 0 (a fraction of omega_P's width)")
    if a.collocation == "boundary":
        _need(0 <= a.collocation_band_fraction <= 1, "algorithm.collocation_band_fraction",
              a.collocation_band_fraction, "need a fraction in [0, 1] of the points in the band")
        _need(a.collocation_band_steps > 0 and math.isfinite(a.collocation_band_steps),
              "algorithm.collocation_band_steps", a.collocation_band_steps,
              "need > 0 (the band's reach in steps)")
        _need(1 <= a.collocation_band_candidates <= 256, "algorithm.collocation_band_candidates",
              a.collocation_band_candidates, "need an integer in 1..256")
    if a.weight_schedule == "sigmoid":
        _need(math.isfinite(a.weight_schedule_center), "algorithm.weight_schedule_center",
              a.weight_schedule_center, "need a finite update count")
        _need(a.weight_schedule_width > 0 and math.isfinite(a.weight_schedule_width),
              "algorithm.weight_schedule_width", a.weight_schedule_width,
              "need > 0 (updates)")
    if a.family == "td3":
        _need(a.reward == "sparse", "algorithm.reward", a.reward, "td3 uses the sparse reward")
        _need(not a.double_q, "algorithm.double_q", a.double_q,
              "td3 has its own clipped double-Q target; drop double_q")
        _need(a.actor_lr > 0, "algorithm.actor_lr", a.actor_lr, "the learning rate must be > 0")
        _need(a.policy_delay >= 1, "algorithm.policy_delay", a.policy_delay,
              "need a positive integer")
        for key in ("explore_noise", "target_noise", "target_noise_clip"):
            _need(a[key] >= 0, f"algorithm.{key}", a[key],
                  "need >= 0 (a fraction of the box's half-width)")
        _need(a.value in ("min", "mean"), "algorithm.value", a.value, "use min or mean")
        _need(a.target_q in ("min", "mean", "blend"), "algorithm.target_q", a.target_q,
              "use min (clipped double Q), mean or blend (target_q_blend min + the rest mean)")
        _need(0.0 <= a.target_q_blend <= 1.0, "algorithm.target_q_blend", a.target_q_blend,
              "need a weight in [0, 1] (the twins' min's; 1 = min, 0 = mean)")
        _need(a.target_max in ("actor", "grid"), "algorithm.target_max", a.target_max,
              "use actor (the target actor's a') or grid (its best with a grid of the box)")
        _need(a.pde_action in ("actor", "grid"), "algorithm.pde_action", a.pde_action,
              "use actor (the PDE at pi(s)) or grid (at the best of pi(s) and a grid)")
        if "grid" in (a.target_max, a.pde_action):
            levels = grid_levels(system.control_dim, a.target_levels)
            _need(2 <= levels and levels ** system.control_dim <= 4096,
                  "algorithm.target_levels", a.target_levels,
                  "need >= 2 levels per control input and at most 4096 grid actions in all")
        _need(a.presquash_penalty >= 0, "algorithm.presquash_penalty", a.presquash_penalty,
              "need >= 0 (0 = no penalty)")
        _need(a.presquash_max > 0, "algorithm.presquash_max", a.presquash_max, "need > 0")
        _need(a.actor_states in ("data", "data_bellman"), "algorithm.actor_states",
              a.actor_states, "use data (the replay sample) or data_bellman (and the Bellman "
              "term's points, h up to tau)")
        _need(a.actor_states == "data" or a.physics in ("bellman", "both"),
              "algorithm.actor_states", a.actor_states,
              "data_bellman needs the Bellman term: set algorithm.physics=bellman (or both)")
        _need(a.policy in ("actor", "greedy"), "algorithm.policy", a.policy,
              "use actor (each member's actor) or greedy (the best of the actor's control and "
              "the grid of the box for the member's critic)")
        _need(a.actor_greedy >= 0, "algorithm.actor_greedy", a.actor_greedy,
              "need >= 0 (0 = no pull toward the grid's best control)")
        _need(a.actor_greedy == 0 or "grid" in (a.target_max, a.pde_action),
              "algorithm.actor_greedy", a.actor_greedy,
              "needs a grid of the box: set algorithm.target_max=grid (or pde_action=grid)")
    _need(a.learning_starts <= a.replay_capacity, "algorithm.learning_starts",
          a.learning_starts, f"must be <= algorithm.replay_capacity={a.replay_capacity}")
    _need(0 <= a.eps_min <= a.eps_start <= 1, "algorithm.eps_start", a.eps_start,
          "need 0 <= eps_min <= eps_start <= 1")
    _need(0 <= a.eps_decay < 1, "algorithm.eps_decay", a.eps_decay, "need 0 <= eps_decay < 1")
    _need(a.boundary_eps >= 0, "algorithm.boundary_eps", a.boundary_eps, "need >= 0")
    net = cfg.network
    _need(len(net.hidden) >= 1 and all(h >= 1 for h in net.hidden), "network.hidden",
          list(net.hidden), "need a non-empty list of positive widths")
    from pirl_cli.learn.activations import ACTIVATIONS

    _need(net.activation in ACTIVATIONS, "network.activation", net.activation,
          f"choose from {sorted(ACTIVATIONS)}")
    return {"system": system, "n_tau": n_tau, "n_tau_D": n_tau_D, "lam": lam}


def with_defaults(saved: DictConfig) -> DictConfig:
    """A saved run config (a checkpoint's) merged onto the schema's defaults: a key added to
    the schema after the run was saved (``network.normalize_inputs``, ``algorithm.double_q``,
    ``algorithm.boundary_actions``, ``algorithm.target_q``...) takes its default, which is what
    the code did before the key existed. Keys the schema does not know are kept; the result is
    a plain (untyped) config, as the saved one was."""
    base = OmegaConf.structured(PirlConfig)
    OmegaConf.set_struct(base, False)
    merged = OmegaConf.merge(base, saved)
    return OmegaConf.create(OmegaConf.to_container(merged, resolve=False))


def resolved_yaml(cfg: DictConfig, **updates: Any) -> str:
    """The fully resolved config as YAML (with derived values such as ``lam`` filled in)."""
    c = OmegaConf.to_container(cfg, resolve=True)
    c.update(updates)
    return OmegaConf.to_yaml(OmegaConf.create(c))


def train_settings(cfg: DictConfig, system=None
                   ) -> DQNSettings | TD3Settings:
    """Check ``cfg`` (:func:`validate_train`) and read it into the settings of
    its algorithm family. ``system`` replaces ``cfg.system`` (tests with their own systems)."""
    derived = validate_train(cfg, system)
    a, net = cfg.algorithm, cfg.network
    common = dict(
        system=derived["system"],
        seeds=tuple(int(cfg.seed) + k for k in range(int(cfg.num_seeds))),
        dtype=getattr(torch, cfg.dtype),
        tau=float(cfg.tau),
        data_steps=derived["n_tau_D"],
        lam=float(derived["lam"]),
        mu=float(cfg.mu),
        hidden=tuple(int(h) for h in net.hidden),
        activation=str(net.activation),
        normalize_inputs=bool(net.normalize_inputs),
        periodic_inputs=bool(net.periodic_inputs),
        lr=float(a.lr),
        lr_final=None if a.lr_final is None else float(a.lr_final),
        lr_decay_episodes=int(a.lr_decay_episodes),
        eta=float(a.eta),
        replay_capacity=int(a.replay_capacity),
        batch_data=int(a.batch_data),
        batch_pde=int(a.batch_pde),
        batch_boundary=int(a.batch_boundary),
        learning_starts=int(a.learning_starts),
        eps_start=float(a.eps_start),
        eps_decay=float(a.eps_decay),
        eps_min=float(a.eps_min),
        boundary_eps=float(a.boundary_eps),
        boundary_lateral=float(a.boundary_lateral),
        shaped_reward=a.reward == "shaped",
        shaping_c=float(a.shaping_c),
        clip_targets=bool(a.clip_targets),
    )
    if a.family == "td3":
        return TD3Settings(
            **common,
            actor_lr=float(a.actor_lr),
            policy_delay=int(a.policy_delay),
            explore_noise=float(a.explore_noise),
            target_noise=float(a.target_noise),
            target_noise_clip=float(a.target_noise_clip),
            target_min_weight={"min": 1.0, "mean": 0.0}.get(a.target_q,
                                                             float(a.target_q_blend)),
            target_levels=grid_levels(derived["system"].control_dim, a.target_levels)
            if "grid" in (a.target_max, a.pde_action)
            else 0,
            target_max_grid=a.target_max == "grid",
            pde_grid=a.pde_action == "grid",
            presquash_penalty=float(a.presquash_penalty),
            presquash_max=float(a.presquash_max),
            actor_greedy=float(a.actor_greedy),
            actor_bellman_states=a.actor_states == "data_bellman",
            physics=str(a.physics),
            bellman_weight=float(a.bellman_weight),
            batch_bellman=int(a.batch_bellman), bellman_rule=str(a.bellman_rule),
            bellman_nodes=int(a.bellman_nodes),
            bellman_network=str(a.bellman_network),
        )
    return DQNSettings(**common, boundary_all_actions=a.boundary_actions == "all",
                       double_q=bool(a.double_q),
                       physics=str(a.physics),
                       bellman_weight=float(a.bellman_weight),
                       batch_bellman=int(a.batch_bellman), bellman_rule=str(a.bellman_rule),
                       bellman_nodes=int(a.bellman_nodes),
                       bellman_network=str(a.bellman_network),
                       collocation=str(a.collocation),
                       collocation_jitter=float(a.collocation_jitter),
                       collocation_band_fraction=float(a.collocation_band_fraction),
                       collocation_band_steps=float(a.collocation_band_steps),
                       collocation_band_candidates=int(a.collocation_band_candidates),
                       weight_schedule=str(a.weight_schedule),
                       weight_schedule_center=float(a.weight_schedule_center),
                       weight_schedule_width=float(a.weight_schedule_width))
