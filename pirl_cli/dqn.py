"""DQN-PIRL: Algorithm 1 (DQN integrated with PINN) for an ensemble of K independent members.

One global step, for every member that still has episodes to do (members are independent runs
with seeds ``seed + k``; nothing couples them but the batched arithmetic; a member that is done
is frozen, see :mod:`pirl_cli.ensemble`):

1. advance each stepping member's stream to its next row of uniforms (:mod:`pirl_cli.rng`);
2. reset members whose episode ended: ``n = N_D``, ``x ~ U(Omega_D)``; a start that is already
   absorbing (outside the safe set, or in the target) has its value, so its one transition is
   terminal with that reward (as Monte Carlo counts it);
3. one no-grad forward of the online network at ``[S_B; S_P; s_k]``: the greedy action for the
   environment and the greedy actions ``a*`` of the collocation points (held constant);
4. epsilon-greedy action, one Euler--Maruyama step, reward, termination (:mod:`.problem`);
5. store the transition; sample ``S_D`` from the member's replay memory;
6. TD targets from the target network; ``L_D``, ``L_P``, ``L_B`` (:mod:`.losses`);
7. one Adam step on ``L = L_D + lam L_P + mu L_B`` and the soft update of the target network,
   for members that are still training and have ``learning_starts`` transitions.
"""

from __future__ import annotations

import numpy as np
import torch
from omegaconf import DictConfig

from . import problem
from .ensemble import EnsembleRun
from .losses import fused_terms_and_grad, td_target
from .model import EnsembleMLP, pad_rows, run_input_map, theta_from_weights
from .optim import MaskedAdam
from .replay import EnsembleReplay
from .rng import ChunkTables, MemberStreams, normals


class DQNTrainer(EnsembleRun):
    """The state of a DQN-PIRL ensemble run and its step (see the module docstring)."""

    def __init__(self, cfg: DictConfig, derived: dict):
        gens = self._init_from_config(cfg, derived)
        a, K, system, dtype = cfg.algorithm, self.K, self.system, self.dtype
        n, w = system.state_dim, system.noise_dim
        self.in_dim = 1 + n
        self.model = EnsembleMLP(self.in_dim, list(cfg.network.hidden), system.num_actions,
                                 cfg.network.activation, gens, dtype=dtype,
                                 input_map=run_input_map(cfg, system, self.tau))
        self.theta = self.model.theta
        self.theta_hat = self.theta.detach().clone()
        self.opt = MaskedAdam(self.theta, lr=a.lr)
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
        # environment
        self.n = torch.zeros(K, dtype=torch.long)
        self.x = torch.zeros(K, n, dtype=dtype)
        self.need_reset = torch.ones(K, dtype=torch.bool)
        self.epsilon = torch.full((K,), float(a.eps_start), dtype=torch.float64)
        self._set_lr()

    def _set_lr(self) -> None:
        self.opt.lr = self.lr_now()

    # ------------------------------------------------------------------------------------
    def _hot(self) -> _HotState:
        """Buffers of the hot path, built on first use; the per-chunk inputs of members whose
        chunk of uniforms is new (a refill or a resume)."""
        hs = getattr(self, "_hot_state", None)
        if hs is None:
            hs = self._hot_state = _HotState(self)
            hs.refresh(self.streams, everyone=True)
        else:
            hs.refresh(self.streams)
        return hs

    def step(self, episodes: int) -> None:
        """One global step of every member still training (the steps of the module docstring)."""
        sys_ = self.system
        active = self.active(episodes)
        everyone = bool(active.all())
        self.streams.advance(None if everyone else active.tolist())  # 1.
        hs = self._hot()
        j = hs.row(self.streams.pos)  # each member's current row of its chunk
        ws = hs.ws
        # 2. reset (a frozen member waits with its reset for a resume)
        reset = self.need_reset if everyone else self.need_reset & active
        start = None
        if hs.any_true(reset):
            self.x = torch.where(reset.unsqueeze(-1), hs.at(hs.x0, j), self.x)
            self.n = torch.where(reset, self.N_D, self.n)
            start = (reset & hs.at(hs.x0_absorbed, j), hs.at(hs.x0_value, j))
            self.need_reset = torch.zeros_like(self.need_reset) if everyone else \
                self.need_reset & ~reset
        # s = problem.to_input(n, x, dt), written into the network's input rows
        torch.mul(self.n.to(self.dtype), sys_.dt, out=hs.s_env_h)
        hs.s_env_x.copy_(self.x)
        ws.s_BP.copy_(hs.at(hs.s_BP, j))
        # 3. greedy actions at [S_B; S_P; s] (no gradient through the argmax)
        q_greedy = ws.greedy(hs.theta)
        ws.greedy_actions(q_greedy)
        # 4. epsilon-greedy, environment step
        explore = hs.at(hs.explore_u, j) < self.epsilon
        a = torch.where(explore, hs.at(hs.a_rand, j), ws.a_env)
        success, n_next, x_next, done = problem.transition(sys_, self.n, self.x,
                                                           self.actions[a], hs.at(hs.xi, j),
                                                           start=start)
        reward = success.to(self.dtype)  # the sparse reward: 1 on a successful end
        if self.shaped:
            reward = problem.shaped_reward(reward, self.x, done, self.shaping_c, sys_)
        if not everyone:  # frozen members do not move
            reward = reward * active
            done = done & active
            n_next = torch.where(active, n_next, self.n)
            x_next = torch.where(active.unsqueeze(-1), x_next, self.x)
        s_next = problem.to_input(n_next, x_next, sys_.dt)
        # 5. store, sample
        self.replay.add(ws.s_env, a, reward, s_next, done, mask=None if everyone else active)
        if hs.replay_ready(self):
            upd = active
            all_upd = everyone
        else:
            upd = active & (self.replay.size >= self.learning_starts)
            all_upd = bool(upd.all())
        if all_upd or bool(upd.any()):
            self._update(hs, j, upd, all_upd)
        # bookkeeping
        if everyone:
            self.epsilon.mul_(1.0 - self.eps_decay).clamp_(min=self.eps_min)
            self.ep_length += 1
            self.steps += 1
        else:
            self.epsilon = torch.where(
                active, torch.clamp(self.epsilon * (1.0 - self.eps_decay), min=self.eps_min),
                self.epsilon)
            self.ep_length += active
            self.steps += active
        self.ep_return += reward
        any_done = bool(done.any())
        if any_done:
            self._end_episodes(done, success, self.epsilon)
            self.need_reset = done if everyone else self.need_reset | done
        # (the cache of any_true: only in lock step, where need_reset is reset or done)
        hs.known_any = (self.need_reset, any_done) if everyone else (None, False)
        self.n, self.x = n_next, x_next

    def _update(self, hs: _HotState, j, upd: torch.Tensor, everyone: bool) -> None:
        ws = hs.ws
        s_D, a_D, r_D, s2_D, done_D = self.replay.sample(hs.at(hs.replay_u, j))
        # 6. TD target from the target network
        q_online = (_forward(self.model, hs.online_layers(self), s2_D) if self.double_q
                    else None)
        y_D = td_target(_forward(self.model, hs.target_layers(self), s2_D), r_D, done_D,
                        q_online)
        terms, grad = fused_terms_and_grad(
            ws, self.system, hs.theta, hs.q_B, s_D=s_D, a_D=a_D, y_D=y_D, s_P=hs.s_P,
            a_P=ws.a_P if ws.nc else None, a_B=None if self.boundary_all else ws.a_B,
            target_B=hs.at(hs.target_B, j), lam=self.lam, mu=self.mu)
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

    # --- state for checkpoints ----------------------------------------------------------
    def state(self) -> dict:
        return {
            "weights": self.weight_tree(),
            "target": {"theta": self.theta_hat.clone()},
            "optim": self.opt.state_dict(),
            "replay": self.replay.state(),
            "rng": self.streams.state(),
            "env": {"n": self.n.clone(), "x": self.x.clone(),
                    "need_reset": self.need_reset.clone()},
            "counters": {"epsilon": self.epsilon.clone(),
                         **{k: v.clone() for k, v in self.counters().items()}},
        }

    def weight_tree(self) -> dict:
        tree = {}
        for i, (w, b) in enumerate(self.model.layers()):
            tree[f"layer{i}"] = {"W": w.detach().clone(), "b": b.detach().squeeze(1).clone()}
        return tree

    def parameters(self) -> list[torch.Tensor]:
        """Every parameter tensor ``[K, ...]`` whose finiteness a checkpoint requires."""
        return [self.theta, self.theta_hat]

    def load(self, st: dict) -> None:
        with torch.no_grad():
            self.theta.copy_(theta_from_weights(st["weights"], self.model))
        # flat arrays of a checkpoint written before the aligned layout are re-laid out
        theta_hat = self.model.from_dense(
            torch.as_tensor(np.asarray(st["target"]["theta"]))).to(self.dtype)
        if theta_hat.shape != self.theta.shape:
            raise ValueError(f"target.theta has shape {tuple(theta_hat.shape)}, expected "
                             f"{tuple(self.theta.shape)}")
        self.theta_hat = theta_hat.clone()
        self.opt.load_state_dict(
            {k: self.model.from_dense(torch.as_tensor(np.asarray(v))) if k in ("m", "v")
             else torch.as_tensor(np.asarray(v)) for k, v in st["optim"].items()})
        self.replay.load(st["replay"])
        self.streams.load(st["rng"])
        env, c = st["env"], st["counters"]
        K, n = self.K, self.system.state_dim
        self.n = _loaded(env["n"], torch.long, (K,), "env.n")
        self.x = _loaded(env["x"], self.dtype, (K, n), "env.x")
        self.need_reset = _loaded(env["need_reset"], torch.bool, (K,), "env.need_reset")
        self.epsilon = _loaded(c["epsilon"], torch.float64, (K,), "counters.epsilon")
        self.load_counters(c)


def _loaded(value, dtype: torch.dtype, shape: tuple, name: str) -> torch.Tensor:
    t = torch.as_tensor(np.asarray(value)).to(dtype)
    if tuple(t.shape) != shape:
        raise ValueError(f"{name} has shape {tuple(t.shape)}, expected {shape}")
    return t.clone()


# --- hot-path helpers (DQNTrainer.step / DQNTrainer._update) ---------------------------------
def _forward(model: EnsembleMLP, layers: list, s: torch.Tensor) -> torch.Tensor:
    """``model(s, theta)`` from precomputed layer views of a ``theta`` that needs no grad (the
    batch padded to aligned rows and trimmed, as in :meth:`EnsembleMLP.forward`)."""
    B = s.shape[1]
    a = pad_rows(s)
    last = len(layers) - 1
    for i, (w, b) in enumerate(layers):
        a = torch.baddbmm(b, a, w)
        if i < last:
            a = model.act.phi(a)
    return a if a.shape[1] == B else a[:, :B]


class _HotState(ChunkTables):
    """What the hot path keeps between steps: the network workspace, layer views of the
    (in-place updated) parameters, and each member's chunk of uniforms turned into per-step
    inputs (:class:`pirl_cli.rng.ChunkTables`: reset states and whether they are absorbing,
    exploration uniforms, random actions, the noise increment, the collocation and boundary
    points)."""

    def __init__(self, tr: DQNTrainer):
        super().__init__(tr.K, lambda b: _chunk_inputs(tr, b))
        self.theta = tr.theta.detach()  # shares storage: sees the optimiser's in-place steps
        self.ws = ws = tr.model.workspace(tr.nB, tr.nP, tr.nD, tr.system.noise_dim, tr.with_pde)
        self.s_env_h, self.s_env_x = ws.s_env[:, 0], ws.s_env[:, 1:]
        self.q_B = ws.zg[-1][:, :tr.nB]
        self.s_P = ws.acts[0][:, ws.p0:ws.p1] if ws.nc else None
        # views of the online parameters (shared storage: they see the optimiser's steps)
        self._online_layers = tr.model.layers(self.theta)
        self.folded = tr.model.input_map is not None  # then layer 0 is recomputed every time
        self.replay_slice = tr.slices["replay"]
        self._hat_src, self._hat_layers = None, None
        self._ready_src = None
        self.known_any = (None, False)

    def prepare(self, streams: MemberStreams, members) -> None:
        super().prepare(streams, members)
        self.replay_u = streams.buf[:, :, self.replay_slice]  # a view: follows refills

    def any_true(self, mask: torch.Tensor) -> bool:
        """``bool(mask.any())``, known without an op when ``mask`` was set by the last step."""
        if mask is self.known_any[0]:
            return self.known_any[1]
        return bool(mask.any())

    def replay_ready(self, tr: DQNTrainer) -> bool:
        """Whether every member has ``learning_starts`` transitions (then for good: the
        replay sizes never shrink, unless a resume replaces them)."""
        size = tr.replay.size
        if size is self._ready_src:
            return True
        if bool((size >= tr.learning_starts).all()):
            self._ready_src = size
            return True
        return False

    def online_layers(self, tr: DQNTrainer) -> list:
        """What the online network applies (:meth:`EnsembleMLP.effective_layers`)."""
        if self.folded:
            return tr.model.effective_layers(self.theta)
        return self._online_layers

    def target_layers(self, tr: DQNTrainer) -> list:
        """What the target network applies (views cached while ``theta_hat`` is the same
        tensor: the soft update is in place)."""
        if self.folded:
            return tr.model.effective_layers(tr.theta_hat.detach())
        if self._hat_src is not tr.theta_hat:  # load() replaces theta_hat
            self._hat_src = tr.theta_hat
            self._hat_layers = tr.model.layers(tr.theta_hat.detach())
        return self._hat_layers


def _chunk_inputs(tr: DQNTrainer, b: torch.Tensor) -> dict[str, torch.Tensor]:
    """One member's per-step inputs from its chunk of uniforms ``b [C, row]``."""
    sys_, sl, C = tr.system, tr.slices, b.shape[0]
    x0 = sys_.omega_D.from_unit(b[:, sl["reset"]])
    nz = b[:, sl["noise"]].reshape(C, 2, -1)
    s_B, target_B = problem.boundary_points(
        sys_, tr.tau, b[:, sl["boundary"]].reshape(C, tr.nB, -1), tr.boundary_eps,
        tr.boundary_lateral)
    if tr.with_pde:
        s_P = problem.pde_points(sys_, tr.tau, b[:, sl["pde"]].reshape(C, tr.nP, -1))
        s_B = torch.cat((s_B, s_P), dim=1)
    absorbed, value = problem.start_status(sys_, x0)
    return {
        "x0": x0,
        "x0_absorbed": absorbed,
        "x0_value": value,
        "explore_u": b[:, sl["explore"]].squeeze(-1).double(),
        "a_rand": torch.clamp((b[:, sl["action"]].squeeze(-1) * tr.A).long(), max=tr.A - 1),
        "xi": normals(nz[:, 0], nz[:, 1]),
        "s_BP": s_B,
        "target_B": target_B,
    }
