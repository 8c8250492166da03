"""Algorithm 1 (DQN integrated with PINN) for an ensemble of K independent members.

``train(cfg, run_dir) -> results`` is the whole job: it builds the system and the networks,
runs the loop below, writes ``checkpoint.h5`` and ``metrics.h5`` and returns a summary.

One global step, for every member at once (members are independent runs with seeds
``seed + k``; nothing couples them but the batched arithmetic):

1. take this step's row of uniforms from each member's stream (:mod:`pirl_cli.rng`);
2. reset members whose episode ended: ``n = N_D``, ``x ~ U(Omega_D)``;
3. one no-grad forward of the online network at ``[s_k; S_B; S_P]``: the greedy action for the
   environment and the greedy actions ``a*`` of the collocation points (held constant);
4. epsilon-greedy action, one Euler--Maruyama step, reward, termination (:mod:`.problem`);
5. store the transition; sample ``S_D`` from the member's replay memory;
6. TD targets from the target network; ``L_D``, ``L_P``, ``L_B`` (:mod:`.losses`);
7. one Adam step on ``L = L_D + lam L_P + mu L_B`` and the soft update of the target network,
   for members that are still training and have ``learning_starts`` transitions.
"""

from __future__ import annotations

import math
import signal
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch
from omegaconf import DictConfig, OmegaConf

from . import problem
from .config import ConfigError, resolved_yaml, validate_train
from .losses import fused_terms_and_grad, td_target
from .model import EnsembleMLP
from .optim import MaskedAdam
from .replay import EnsembleReplay
from .rng import MemberStreams, normals
from .storage import (
    CHECKPOINT_FORMAT,
    METRICS_FORMAT,
    atomic_h5,
    open_pirl_file,
    read_tree,
    stamp,
    write_tree,
)

METRIC_COLUMNS = ("return", "safe", "length", "epsilon", "loss_data", "loss_pde",
                  "loss_boundary", "loss_total", "updates")
LOSS_TERMS = ("data", "pde", "boundary")
# keys a resumed run may change; every other key must match the checkpoint's config
RESUMABLE_KEYS = {"episodes", "progress", "checkpoint_every", "threads", "resume", "device"}


class NonFiniteLoss(RuntimeError):
    pass


class Trainer:
    """The state of an ensemble training run and its step (see the module docstring)."""

    def __init__(self, cfg: DictConfig, derived: dict):
        self.cfg = cfg
        self.system = system = derived["system"]
        self.lam = float(derived["lam"])
        self.mu = float(cfg.mu)
        self.N_D = derived["n_tau_D"]
        self.tau = float(cfg.tau)
        a = cfg.algorithm
        self.K = K = int(cfg.num_seeds)
        self.dtype = dtype = getattr(torch, cfg.dtype)
        self.seeds = [int(cfg.seed) + k for k in range(K)]
        gens = [torch.Generator().manual_seed(s) for s in self.seeds]
        n, w = system.state_dim, system.noise_dim
        self.in_dim = 1 + n
        self.model = EnsembleMLP(self.in_dim, list(cfg.network.hidden), system.num_actions,
                                 cfg.network.activation, gens, dtype=dtype)
        self.theta = self.model.theta
        self.theta_hat = self.theta.detach().clone()
        self.opt = MaskedAdam(self.theta, lr=a.lr)
        self.lr, self.lr_final = float(a.lr), (None if a.lr_final is None else float(a.lr_final))
        self.lr_decay_episodes = int(a.lr_decay_episodes)
        self.eta = float(a.eta)
        self.replay = EnsembleReplay(K, int(a.replay_capacity), self.in_dim, dtype)
        self.nD, self.nP, self.nB = int(a.batch_data), int(a.batch_pde), int(a.batch_boundary)
        # layout of one step's row of uniforms
        sizes = {"reset": n, "explore": 1, "action": 1, "noise": 2 * w, "replay": self.nD,
                 "pde": self.nP * (1 + n), "boundary": self.nB * (2 + n)}
        self.slices: dict[str, slice] = {}
        off = 0
        for key, size in sizes.items():
            self.slices[key] = slice(off, off + size)
            off += size
        self.streams = MemberStreams(gens, row=off, dtype=dtype)
        self.actions = system.actions.to(dtype)
        self.A = system.num_actions
        self.with_pde = self.lam > 0
        self.shaped = a.reward == "shaped"
        self.shaping_c = float(a.shaping_c)
        self.learning_starts = int(a.learning_starts)
        self.boundary_eps = float(a.boundary_eps)
        self.boundary_lateral = float(a.boundary_lateral)
        self.boundary_all = a.get("boundary_actions", "greedy") == "all"
        self.double_q = bool(a.get("double_q", False))
        self.eps_min, self.eps_decay = float(a.eps_min), float(a.eps_decay)
        # environment and counters
        self.n = torch.zeros(K, dtype=torch.long)
        self.x = torch.zeros(K, n, dtype=dtype)
        self.need_reset = torch.ones(K, dtype=torch.bool)
        self.epsilon = torch.full((K,), float(a.eps_start), dtype=torch.float64)
        self.episodes_done = torch.zeros(K, dtype=torch.long)
        self.updates = torch.zeros(K, dtype=torch.long)
        self.global_step = 0
        self.ep_return = torch.zeros(K, dtype=torch.float64)
        self.ep_length = torch.zeros(K, dtype=torch.long)
        self.ep_loss = torch.zeros(K, len(LOSS_TERMS) + 1, dtype=torch.float64)
        self.ep_updates = torch.zeros(K, dtype=torch.long)
        self.records: list[list[tuple]] = [[] for _ in range(K)]
        self._set_lr()

    # ------------------------------------------------------------------------------------
    def _hot(self) -> _HotState:
        """Buffers of the hot path, built on first use (and rebuilt if replaced)."""
        hs = getattr(self, "_hot_state", None)
        if hs is None or hs.theta_src is not self.theta:
            hs = _HotState(self)
            self._hot_state = hs
        if hs.chunk_src is not self.streams.buf:  # a new chunk of uniforms (or a resume)
            hs.prepare_chunk(self)
        return hs

    def step(self, episodes: int) -> None:
        """One global step of every member (the numbered steps of the module docstring)."""
        sys_ = self.system
        active = self.episodes_done < episodes
        self.streams.next()  # 1. (this step's row: column j of the chunk prepared by _hot)
        hs = self._hot()
        j = self.streams.pos - 1
        ws = hs.ws
        # 2. reset
        if hs.any_true(self.need_reset):
            self.x = torch.where(self.need_reset.unsqueeze(-1), hs.x0[:, j], self.x)
            self.n = torch.where(self.need_reset, self.N_D, self.n)
            self.need_reset = torch.zeros_like(self.need_reset)
        # s = problem.to_input(n, x, dt), written into the network's input rows
        torch.mul(self.n.to(self.dtype), sys_.dt, out=hs.s_env_h)
        hs.s_env_x.copy_(self.x)
        ws.s_BP.copy_(hs.s_BP[:, j])
        # 3. greedy actions at [S_B; S_P; s] (no gradient through the argmax)
        q_greedy = ws.greedy(hs.theta)
        ws.greedy_actions(q_greedy)
        # 4. epsilon-greedy, environment step
        explore = hs.explore_u[:, j] < self.epsilon
        a = torch.where(explore, hs.a_rand[:, j], ws.a_env)
        reward, n_next, x_next, done = problem.transition(sys_, self.n, self.x,
                                                          self.actions[a], hs.xi[:, j])
        if self.shaped:
            reward = problem.shaped_reward(reward, self.x, done, self.shaping_c)
        s_next = problem.to_input(n_next, x_next, sys_.dt)
        # 5. store, sample
        self.replay.add(ws.s_env, a, reward, s_next, done)
        everyone = bool(active.all())
        if hs.replay_ready(self):
            upd = active
        else:
            upd = active & (self.replay.size >= self.learning_starts)
            everyone = everyone and bool(upd.all())
        if everyone or bool(upd.any()):
            self._update(hs, j, upd, q_greedy, everyone)
        # bookkeeping
        if everyone:
            self.epsilon.mul_(1.0 - self.eps_decay).clamp_(min=self.eps_min)
        else:
            self.epsilon = torch.where(
                active, torch.clamp(self.epsilon * (1.0 - self.eps_decay), min=self.eps_min),
                self.epsilon)
        self.ep_return += reward
        self.ep_length += 1
        self.global_step += 1
        any_done = bool(done.any())
        if any_done:
            # a safe episode ends with the reward transition out of n = 0
            self._end_episodes(done & active, safe_end=n_next < 0)
            self.need_reset = done
        hs.known_any = (self.need_reset, any_done)
        self.n, self.x = n_next, x_next

    def _update(self, hs: _HotState, j: int, upd: torch.Tensor, q_greedy: torch.Tensor,
                everyone: bool) -> None:
        ws = hs.ws
        s_D, a_D, r_D, s2_D, done_D = self.replay.sample(hs.replay_u[:, j])
        # 6. TD target from the target network
        q_online = (_forward(self.model, hs.online_layers, s2_D) if self.double_q
                    else None)
        y_D = td_target(_forward(self.model, hs.target_layers(self), s2_D), r_D, done_D,
                        q_online)
        terms, grad = fused_terms_and_grad(
            ws, self.system, hs.theta, hs.q_B, s_D=s_D, a_D=a_D, y_D=y_D, s_P=hs.s_P,
            a_P=ws.a_P if ws.nc else None, a_B=None if self.boundary_all else ws.a_B,
            target_B=hs.target_B[:, j],
            lam=self.lam, mu=self.mu)
        # 7. members are independent: the gradient of the sum is each member's own gradient
        self.opt.step(grad, upd, everyone=everyone)
        if everyone:
            self.theta_hat.lerp_(hs.theta, self.eta)
            self.ep_loss += terms
            self.ep_updates += 1
            self.updates += 1
        else:
            w = (self.eta * upd.to(self.theta.dtype)).unsqueeze(-1)
            self.theta_hat.lerp_(hs.theta, w)
            self.ep_loss += terms.double() * upd.to(torch.float64).unsqueeze(-1)
            self.ep_updates += upd
            self.updates += upd

    def _end_episodes(self, ended: torch.Tensor, safe_end: torch.Tensor) -> None:
        for k in torch.nonzero(ended).flatten().tolist():
            nu = int(self.ep_updates[k])
            losses = (self.ep_loss[k] / nu).tolist() if nu else [math.nan] * 4
            if nu and not all(math.isfinite(v) for v in losses):
                bad = [t for t, v in zip((*LOSS_TERMS, "total"), losses, strict=True)
                       if not math.isfinite(v)][0]
                raise NonFiniteLoss(
                    f"loss term {bad!r} became non-finite in episode "
                    f"{int(self.episodes_done[k]) + 1} of member {k} (seed {self.seeds[k]})")
            safe = float(safe_end[k])
            self.records[k].append((float(self.ep_return[k]), safe, int(self.ep_length[k]),
                                    float(self.epsilon[k]), *losses, nu))
            self.episodes_done[k] += 1
        self.ep_return[ended] = 0.0
        self.ep_length[ended] = 0
        self.ep_loss[ended] = 0.0
        self.ep_updates[ended] = 0
        self._set_lr()

    def _set_lr(self) -> None:
        """Cosine learning-rate schedule from ``lr`` to ``lr_final`` over the first
        ``lr_decay_episodes`` of each member's own episodes, then constant (``lr_final: null``
        keeps ``lr`` constant). It does not depend on the run's planned length, so a run
        extended by a resume follows the same schedule as one planned that long."""
        if self.lr_final is None:
            return
        frac = (self.episodes_done.double() / self.lr_decay_episodes).clamp(0.0, 1.0)
        self.opt.lr = self.lr_final + (self.lr - self.lr_final) * 0.5 * (
            1.0 + torch.cos(math.pi * frac))

    # --- state for checkpoints ----------------------------------------------------------
    def state(self) -> dict:
        return {
            "weights": self.weight_tree(),
            "target": {"theta": self.theta_hat.clone()},
            "optim": self.opt.state_dict(),
            "replay": self.replay.state(),
            "rng": self.streams.state(),
            "env": {"n": self.n, "x": self.x, "need_reset": self.need_reset},
            "counters": {
                "epsilon": self.epsilon, "episodes_done": self.episodes_done,
                "updates": self.updates, "global_step": torch.tensor(self.global_step),
                "ep_return": self.ep_return, "ep_length": self.ep_length,
                "ep_loss": self.ep_loss, "ep_updates": self.ep_updates,
            },
        }

    def weight_tree(self) -> dict:
        tree = {}
        for i, (w, b) in enumerate(self.model.layers()):
            tree[f"layer{i}"] = {"W": w.detach().clone(), "b": b.detach().squeeze(1).clone()}
        return tree

    def load(self, st: dict) -> None:
        with torch.no_grad():
            self.theta.copy_(theta_from_weights(st["weights"], self.model))
        self.theta_hat = torch.as_tensor(st["target"]["theta"], dtype=self.dtype).clone()
        self.opt.load_state_dict({k: torch.as_tensor(v) for k, v in st["optim"].items()})
        self.replay.load(st["replay"])
        self.streams.load(st["rng"])
        env, c = st["env"], st["counters"]
        self.n = torch.as_tensor(env["n"], dtype=torch.long).clone()
        self.x = torch.as_tensor(env["x"], dtype=self.dtype).clone()
        self.need_reset = torch.as_tensor(env["need_reset"], dtype=torch.bool).clone()
        self.epsilon = torch.as_tensor(c["epsilon"], dtype=torch.float64).clone()
        self.episodes_done = torch.as_tensor(c["episodes_done"], dtype=torch.long).clone()
        self.updates = torch.as_tensor(c["updates"], dtype=torch.long).clone()
        self.global_step = int(c["global_step"])
        self.ep_return = torch.as_tensor(c["ep_return"], dtype=torch.float64).clone()
        self.ep_length = torch.as_tensor(c["ep_length"], dtype=torch.long).clone()
        self.ep_loss = torch.as_tensor(c["ep_loss"], dtype=torch.float64).clone()
        self.ep_updates = torch.as_tensor(c["ep_updates"], dtype=torch.long).clone()
        self._set_lr()

    def metrics_arrays(self) -> dict[str, np.ndarray]:
        E = min(len(r) for r in self.records)
        out = {}
        for j, col in enumerate(METRIC_COLUMNS):
            out[col] = np.array([[rec[e][j] for e in range(E)] for rec in self.records],
                                dtype=np.int64 if col in ("length", "updates") else np.float64)
        return out

    def load_records(self, arrays: dict) -> None:
        K, E = np.asarray(arrays["return"]).shape
        self.records = [[tuple(np.asarray(arrays[c])[k, e].item() for c in METRIC_COLUMNS)
                         for e in range(E)] for k in range(K)]


# --- hot-path helpers (Trainer.step / Trainer._update) ---------------------------------------
def _forward(model: EnsembleMLP, layers: list, s: torch.Tensor) -> torch.Tensor:
    """``model(s, theta)`` from precomputed layer views of a ``theta`` that needs no grad."""
    a = s
    last = len(layers) - 1
    for i, (w, b) in enumerate(layers):
        a = torch.baddbmm(b, a, w)
        if i < last:
            a = model.act.phi(a)
    return a


class _HotState:
    """What the hot path keeps between steps: the network workspace, layer views of the
    (in-place updated) parameters, and this chunk of uniforms turned into per-step inputs.

    The stream rows come in chunks (:class:`pirl_cli.rng.MemberStreams`); everything in a row that
    does not depend on the state (reset states, exploration uniforms, random actions, the noise
    increment, the collocation and boundary points) is computed once per chunk, per member
    (so a member's numbers do not depend on K), with exactly the per-row formulas.
    """

    def __init__(self, tr: Trainer):
        self.theta_src = tr.theta
        self.theta = tr.theta.detach()  # shares storage: sees the optimiser's in-place steps
        self.ws = ws = tr.model.workspace(tr.nB, tr.nP, tr.nD, tr.system.noise_dim, tr.with_pde)
        self.s_env_h, self.s_env_x = ws.s_env[:, 0], ws.s_env[:, 1:]
        self.q_B = ws.zg[-1][:, :tr.nB]
        self.s_P = ws.acts[0][:, ws.p0:ws.p1] if ws.nc else None
        # views of the online parameters (shared storage: they see the optimiser's steps)
        self.online_layers = tr.model.layers(self.theta)
        self.chunk_src = None
        self._hat_src, self._hat_layers = None, None
        self._ready_src = None
        self.known_any = (None, False)

    def any_true(self, mask: torch.Tensor) -> bool:
        """``bool(mask.any())``, known without an op when ``mask`` was set by the last step."""
        if mask is self.known_any[0]:
            return self.known_any[1]
        return bool(mask.any())

    def replay_ready(self, tr: Trainer) -> bool:
        """Whether every member has ``learning_starts`` transitions (then for good: the
        replay sizes never shrink, unless a resume replaces them)."""
        size = tr.replay.size
        if size is self._ready_src:
            return True
        if bool((size >= tr.learning_starts).all()):
            self._ready_src = size
            return True
        return False

    def target_layers(self, tr: Trainer) -> list:
        if self._hat_src is not tr.theta_hat:  # load() replaces theta_hat
            self._hat_src = tr.theta_hat
            self._hat_layers = tr.model.layers(tr.theta_hat.detach())
        return self._hat_layers

    def prepare_chunk(self, tr: Trainer) -> None:
        buf = tr.streams.buf  # [K, C, row]
        sys_, sl, K, C = tr.system, tr.slices, buf.shape[0], buf.shape[1]
        x0, exp_u, a_rand, xi, s_BP, t_B = [], [], [], [], [], []
        for k in range(K):
            b = buf[k]
            x0.append(sys_.omega_D.from_unit(b[:, sl["reset"]]))
            exp_u.append(b[:, sl["explore"]].squeeze(-1).double())
            a_rand.append(torch.clamp((b[:, sl["action"]].squeeze(-1) * tr.A).long(),
                                      max=tr.A - 1))
            nz = b[:, sl["noise"]].reshape(C, 2, -1)
            xi.append(normals(nz[:, 0], nz[:, 1]))
            s_B, target_B = problem.boundary_points(
                sys_, tr.tau, b[:, sl["boundary"]].reshape(C, tr.nB, -1), tr.boundary_eps,
                tr.boundary_lateral)
            if tr.with_pde:
                s_P = problem.pde_points(sys_, tr.tau, b[:, sl["pde"]].reshape(C, tr.nP, -1))
                s_B = torch.cat((s_B, s_P), dim=1)
            s_BP.append(s_B)
            t_B.append(target_B)
        self.x0, self.explore_u, self.a_rand = torch.stack(x0), torch.stack(exp_u), \
            torch.stack(a_rand)
        self.xi, self.s_BP, self.target_B = torch.stack(xi), torch.stack(s_BP), torch.stack(t_B)
        self.replay_u = buf[:, :, sl["replay"]]
        self.chunk_src = buf


def theta_from_weights(tree: dict, model: EnsembleMLP) -> torch.Tensor:
    """Flatten ``weights/layer{i}/{W,b}`` back into ``theta [K, P]`` (checking shapes)."""
    parts = []
    for i, (_off, fi, fo) in enumerate(model._shapes):
        w = torch.as_tensor(np.asarray(tree[f"layer{i}"]["W"]))
        b = torch.as_tensor(np.asarray(tree[f"layer{i}"]["b"]))
        if tuple(w.shape[1:]) != (fi, fo) or tuple(b.shape[1:]) != (fo,):
            raise ValueError(f"layer{i} has shape {tuple(w.shape)}, the network needs "
                             f"[K, {fi}, {fo}]")
        parts += [w.reshape(w.shape[0], -1), b]
    return torch.cat(parts, dim=1).to(model.theta.dtype)


# --- files ----------------------------------------------------------------------------------
def save_checkpoint(path: Path, trainer: Trainer, config_yaml: str) -> None:
    st = trainer.state()
    with atomic_h5(path) as f:
        stamp(f, CHECKPOINT_FORMAT, config_yaml)
        f.attrs["system"] = trainer.system.name
        f.attrs["num_members"] = trainer.K
        f.attrs["global_step"] = trainer.global_step
        f.attrs["seeds"] = np.asarray(trainer.seeds)
        write_tree(f, st)
        f.create_dataset("episodes", data=trainer.episodes_done.numpy(), track_times=False)
        g = f.create_group("metrics")
        write_tree(g, trainer.metrics_arrays())


def save_metrics(path: Path, trainer: Trainer, config_yaml: str) -> None:
    with atomic_h5(path) as f:
        stamp(f, METRICS_FORMAT, config_yaml)
        f.attrs["columns"] = ",".join(METRIC_COLUMNS)
        f.attrs["seeds"] = np.asarray(trainer.seeds)
        write_tree(f.create_group("episodes"), trainer.metrics_arrays())


def load_checkpoint(path: str | Path) -> tuple[DictConfig, dict]:
    """``(config, state tree)`` of a checkpoint; StorageError on a bad file."""
    with open_pirl_file(path, CHECKPOINT_FORMAT) as f:
        cfg = OmegaConf.create(str(f.attrs["config"]))
        tree = read_tree(f)
    return cfg, tree


def _merge_resume(cfg: DictConfig, ckpt_cfg: DictConfig, overrides: list[str]) -> DictConfig:
    """The checkpoint's config, with the keys the user gave explicitly checked against it.

    Resumable keys (:data:`RESUMABLE_KEYS`) take the new value; any other key given on the
    command line must equal the checkpoint's, else a ConfigError names it.
    """
    merged = OmegaConf.to_container(ckpt_cfg, resolve=True)
    cur = OmegaConf.create(OmegaConf.to_container(cfg, resolve=True))
    for o in overrides:
        if "=" not in o:
            continue
        key = o.split("=", 1)[0].lstrip("+~").replace("/", ".")
        if key.startswith("hydra"):
            continue
        if key.split(".")[0] in RESUMABLE_KEYS:
            merged[key.split(".")[0]] = cur[key.split(".")[0]]
            continue
        new, old = OmegaConf.select(cur, key), OmegaConf.select(ckpt_cfg, key)
        if new != old:
            raise ConfigError(
                f"resume: {key}={new!r} differs from the checkpoint's value {old!r}; a resumed "
                f"run keeps its config (only {sorted(RESUMABLE_KEYS - {'resume'})} may change)")
    merged["resume"] = cur["resume"]
    return OmegaConf.create(merged)


def _mean(a: np.ndarray) -> float:
    """Mean of the finite entries (NaN marks episodes without updates); NaN if none."""
    a = a[np.isfinite(a)]
    return float(a.mean()) if a.size else math.nan


def train(cfg: DictConfig, run_dir: str | Path, overrides: list[str] | None = None,
          on_progress: Callable[[Trainer], None] | None = None) -> dict:
    """Train per ``cfg`` into ``run_dir``; return a summary (paths, counts, final metrics)."""
    t0 = time.perf_counter()
    run_dir = Path(run_dir)
    ckpt_tree = None
    if cfg.resume:
        ckpt_cfg, ckpt_tree = load_checkpoint(cfg.resume)
        cfg = _merge_resume(cfg, ckpt_cfg, overrides or [])
    derived = validate_train(cfg)
    torch.set_num_threads(int(cfg.threads))
    trainer = Trainer(cfg, derived)
    config_yaml = resolved_yaml(cfg, lam=trainer.lam, resume=None)
    episodes = int(cfg.episodes)
    if ckpt_tree is not None:
        try:
            trainer.load(ckpt_tree)
            trainer.load_records(ckpt_tree["metrics"])
        except (KeyError, ValueError, RuntimeError) as exc:
            raise ConfigError(f"resume={cfg.resume}: checkpoint does not match its config "
                              f"({exc})") from None
    ckpt_path, metrics_path = run_dir / "checkpoint.h5", run_dir / "metrics.h5"
    every = int(cfg.checkpoint_every)
    snapshots = sorted({int(e) for e in cfg.snapshots})
    next_ckpt = (int(trainer.episodes_done.min()) // every + 1) * every

    def save() -> None:
        save_checkpoint(ckpt_path, trainer, config_yaml)
        save_metrics(metrics_path, trainer, config_yaml)

    stop = {"signal": None}

    def _handler(signum, frame):  # noqa: ARG001
        stop["signal"] = signum

    old_handlers = {}
    for sig in (signal.SIGINT, signal.SIGTERM):
        try:
            old_handlers[sig] = signal.signal(sig, _handler)
        except ValueError:  # not the main thread (some launchers)
            pass
    try:
        while int(trainer.episodes_done.min()) < episodes:
            before = int(trainer.episodes_done.min())
            try:
                trainer.step(episodes)
            except NonFiniteLoss:
                if not ckpt_path.exists():
                    save()  # nothing good yet on disk: keep what we have for inspection
                raise
            done_min = int(trainer.episodes_done.min())
            if done_min != before:
                if on_progress is not None:
                    on_progress(trainer)
                if done_min >= next_ckpt and done_min < episodes:
                    save()
                    next_ckpt = (done_min // every + 1) * every
                for e in [e for e in snapshots if before < e <= done_min]:
                    # a kept copy of the state after e episodes (Fig. 3: policy after 500/1000..)
                    save_checkpoint(run_dir / f"checkpoint_ep{e}.h5", trainer, config_yaml)
            if stop["signal"] is not None:
                break
        save()
    finally:
        for sig, h in old_handlers.items():
            signal.signal(sig, h)
    m = trainer.metrics_arrays()
    last = slice(max(0, m["return"].shape[1] - 100), None)
    results = {
        "run_dir": str(run_dir),
        "checkpoint": str(ckpt_path),
        "metrics": str(metrics_path),
        "system": trainer.system.name,
        "members": trainer.K,
        "seeds": trainer.seeds,
        "episodes": int(trainer.episodes_done.min()),
        "updates": int(trainer.updates.sum()),
        "steps": trainer.global_step,
        "wall_s": time.perf_counter() - t0,
        "lam": trainer.lam,
        "mu": trainer.mu,
        "final": {
            "mean_return_last100": _mean(m["return"][:, last]),
            "safe_rate_last100": _mean(m["safe"][:, last]),
            "unsafe_episodes": int(np.sum(1 - m["safe"])),
            **{f"loss_{t}": _mean(m[f"loss_{t}"][:, last]) for t in (*LOSS_TERMS, "total")},
        },
        "interrupted": stop["signal"] is not None,
    }
    if stop["signal"] is not None:
        print(f"pirl: interrupted by signal {stop['signal']}; checkpoint saved to {ckpt_path}",
              file=sys.stderr)
    return results
