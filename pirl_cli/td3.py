"""TD3-PIRL: an actor-critic PIRL for continuous control boxes (issue 13), for an ensemble of K
independent members, on the same footing as DQN-PIRL (:mod:`pirl_cli.dqn`).

Per member: an actor ``pi(s)``, an MLP ``[h, x] -> R^m`` squashed into the system's control box
(``u = c + r tanh(z)``, centre ``c``, half-width ``r``), twin critics ``Q_1, Q_2([h, x, a])``
and target copies of all three (Fujimoto et al. 2018, TD3). One global step, for every member
still training (finished members are frozen, :mod:`pirl_cli.ensemble`):

1. advance each stepping member's stream to its next row of uniforms;
2. reset members whose episode ended (an absorbing start: one terminal transition);
3. the actor at the environment state and at the collocation points ``S_P`` (no gradient);
4. exploration: with probability epsilon (the DQN's schedule) a uniform control from the box,
   else ``pi(s) + N(0, (explore_noise r)^2)`` clipped to the box; one Euler--Maruyama step;
5. store ``(s, a, r, s', done)`` (``a`` the control value); sample ``S_D``;
6. the TD target with target-policy smoothing and clipped double Q:
   ``a' = clip(pi_hat(s') + clip(eps, -c r, c r), box)``, ``eps ~ N(0, (target_noise r)^2)``,
   ``y = r + (1 - done) min_i Qhat_i(s', a')`` (undiscounted; ``algorithm.target_q=mean``
   takes the twins' mean instead: undiscounted, the min's downward bias adds up over the
   ``N`` steps of an episode instead of fading with a discount);
7. one Adam step of both critics on ``L = L_D + lam L_P + mu L_B``: ``L_P`` the PDE residual of
   each critic at ``S_P`` with ``a* = pi(s)`` held constant (tangents zero on the action input:
   the operator of the DQN variant, the 1/2 on the trace, the action value in the drift and
   diffusion), ``L_B`` the boundary conditions at ``S_B`` on actions drawn uniformly from the box
   (they hold for every action); computed by the same fused forward-mode workspace as the DQN
   (:class:`pirl_cli.model.JetWorkspace` with one output and inputs ``[h, x, a]``);
8. every ``policy_delay``-th update of a member: one Adam step of its actor on
   ``-mean Q_1(s, pi(s)) + beta mean relu(|z| - z_max)^2`` over ``S_D`` (autograd through
   ``Q_1``'s input; ``z`` the actor's output before the squash, ``beta =
   algorithm.presquash_penalty``, ``z_max = algorithm.presquash_max``), and the soft update of
   the target actor and critics (``eta``). The penalty is zero while ``|z| <= z_max`` (``tanh(3)
   = 0.995``: the box's edge stays reachable, as a bang-bang optimum needs). Without it an actor
   that an early critic pushes into a corner of the box stays there: ``tanh'(z)`` vanishes, and
   so does the critic's gradient through it (measured on planar: |z| of 5 to 16 at 95-100% of
   the states, every member's policy a constant corner).

The twin critics of the K members are one ensemble of 2K networks: rows ``0..K-1`` are the
members' ``Q_1``, rows ``K..2K-1`` their ``Q_2`` (member ``k``'s generator draws its ``Q_1``, then
its ``Q_2``, then its actor: the same numbers for any K). Checkpoints store them member-first,
``[K, 2, ...]``. Each critic has a second, unused output (:data:`padded_outputs(1)`): a batched
matrix product with a single output column takes a path whose rounding depends on the batch
(here: the number of members), and a member must not depend on K. No loss reads the spare
column, so its weights get zero gradients and never move.
"""

from __future__ import annotations

import numpy as np
import torch
from omegaconf import DictConfig

from . import problem
from .ensemble import EnsembleRun
from .losses import fused_terms_and_grad
from .model import EnsembleMLP, padded_outputs, run_input_map, theta_from_weights
from .optim import MaskedAdam
from .replay import EnsembleReplay
from .rng import ChunkTables, MemberStreams, normals

VALUES = ("min", "mean")


def squash(z: torch.Tensor, centre: torch.Tensor, half: torch.Tensor) -> torch.Tensor:
    """The actor's output into the control box: ``u = c + r tanh(z)``."""
    return centre + half * torch.tanh(z)


class TD3Trainer(EnsembleRun):
    """The state of a TD3-PIRL ensemble run and its step (see the module docstring)."""

    def __init__(self, cfg: DictConfig, derived: dict):
        gens = self._init_from_config(cfg, derived)
        a, K, system, dtype = cfg.algorithm, self.K, self.system, self.dtype
        n, w, m = system.state_dim, system.noise_dim, system.control_dim
        self.n, self.m = n, m
        self.s_dim, self.in_dim = 1 + n, 1 + n + m
        hidden, act = list(cfg.network.hidden), cfg.network.activation
        # twin critics: [Q_1 of every member | Q_2 of every member]; then the actors
        self.critic = EnsembleMLP(self.in_dim, hidden, padded_outputs(1), act, gens + gens,
                                  dtype=dtype,
                                  input_map=run_input_map(cfg, system, self.tau, True))
        self.actor = EnsembleMLP(self.s_dim, hidden, padded_outputs(m), act, gens, dtype=dtype,
                                 input_map=run_input_map(cfg, system, self.tau))
        self.theta = self.critic.theta  # [2K, P]
        self.phi = self.actor.theta  # [K, P_a]
        self.theta_hat = self.theta.detach().clone()
        self.phi_hat = self.phi.detach().clone()
        self.opt = MaskedAdam(self.theta, lr=a.lr)
        self.actor_lr = float(a.actor_lr)
        self.opt_actor = MaskedAdam(self.phi, lr=self.actor_lr)
        self.eta = float(a.eta)
        self.policy_delay = int(a.policy_delay)
        self.target_min = str(a.get("target_q", "min")) == "min"
        self.z_penalty = float(a.get("presquash_penalty", 0.0))
        self.z_max = float(a.get("presquash_max", 3.0))
        box = system.control_box.to(dtype)
        self.lo, self.hi = box[:, 0], box[:, 1]
        self.centre, self.half = (self.hi + self.lo) / 2, (self.hi - self.lo) / 2
        self.explore_noise = float(a.explore_noise)
        self.target_noise, self.target_clip = float(a.target_noise), float(a.target_noise_clip)
        self.replay = EnsembleReplay(K, int(a.replay_capacity), self.s_dim, dtype, action_dim=m)
        self.nD, self.nP, self.nB = int(a.batch_data), int(a.batch_pde), int(a.batch_boundary)
        sizes = {"reset": n, "explore": 1, "random_action": m, "explore_noise": 2 * m,
                 "noise": 2 * w, "replay": self.nD, "pde": self.nP * (1 + n),
                 "boundary": self.nB * (2 + n), "boundary_action": self.nB * m,
                 "target_noise": self.nD * 2 * m}
        self.slices: dict[str, slice] = {}
        off = 0
        for key, size in sizes.items():
            self.slices[key] = slice(off, off + size)
            off += size
        self.streams = MemberStreams(gens, row=off, dtype=dtype)
        self.with_pde = self.lam > 0
        self.learning_starts = int(a.learning_starts)
        self.boundary_eps = float(a.boundary_eps)
        self.boundary_lateral = float(a.boundary_lateral)
        self.eps_min, self.eps_decay = float(a.eps_min), float(a.eps_decay)
        self.n_env = torch.zeros(K, dtype=torch.long)
        self.x = torch.zeros(K, n, dtype=dtype)
        self.need_reset = torch.ones(K, dtype=torch.bool)
        self.epsilon = torch.full((K,), float(a.eps_start), dtype=torch.float64)
        self._set_lr()

    def _set_lr(self) -> None:
        """The cosine schedule of both critics (``lr``) and the actor (scaled to ``actor_lr``)."""
        lr = self.lr_now()
        if isinstance(lr, torch.Tensor):
            self.opt.lr = torch.cat((lr, lr))
            self.opt_actor.lr = lr * (self.actor_lr / self.lr)
        else:
            self.opt.lr, self.opt_actor.lr = lr, self.actor_lr

    def parameters(self) -> list[torch.Tensor]:
        return [self.theta.reshape(2, self.K, -1).transpose(0, 1), self.phi,
                self.theta_hat.reshape(2, self.K, -1).transpose(0, 1), self.phi_hat]

    # --- networks ------------------------------------------------------------------------
    def act(self, phi: torch.Tensor, s: torch.Tensor) -> torch.Tensor:
        """``pi(s)`` for ``s [K, B, 1 + n]`` with actor parameters ``phi [K, P_a]``."""
        return squash(self.actor(s, phi)[..., :self.m], self.centre, self.half)

    def q_pair(self, theta: torch.Tensor, s: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        """``[Q_1, Q_2]([s, a])``: ``[2, K, B]`` for ``s [K, B, 1 + n]``, ``a [K, B, m]``."""
        inp = torch.cat((s, a), dim=-1)
        return self.critic(torch.cat((inp, inp)), theta)[..., 0].view(2, self.K, -1)

    def actor_loss(self, phi: torch.Tensor, theta_q1: torch.Tensor, s: torch.Tensor
                   ) -> torch.Tensor:
        """Each member's actor loss ``[K]``: ``-mean_s Q_1(s, pi(s)) + beta mean relu(|z| -
        z_max)^2`` (``z`` the pre-squash output; step 8 of the module docstring)."""
        z = self.actor(s, phi)[..., :self.m]
        pi = squash(z, self.centre, self.half)
        loss = -self.critic(torch.cat((s, pi), -1), theta_q1)[..., 0].mean(-1)
        if self.z_penalty > 0:  # keep the actor out of tanh's flat tails
            excess = torch.relu(z.abs() - self.z_max)
            loss = loss + self.z_penalty * excess.square().mean((-2, -1))
        return loss

    # --- the step --------------------------------------------------------------------------
    def _hot(self) -> _TD3Hot:
        hs = getattr(self, "_hot_state", None)
        if hs is None:
            hs = self._hot_state = _TD3Hot(self)
            hs.refresh(self.streams, everyone=True)
        else:
            hs.refresh(self.streams)
        return hs

    def step(self, episodes: int) -> None:
        sys_ = self.system
        active = self.active(episodes)
        everyone = bool(active.all())
        self.streams.advance(None if everyone else active.tolist())  # 1.
        hs = self._hot()
        j = hs.row(self.streams.pos)
        reset = self.need_reset if everyone else self.need_reset & active  # 2.
        start = None
        if bool(reset.any()):
            self.x = torch.where(reset.unsqueeze(-1), hs.at(hs.x0, j), self.x)
            self.n_env = torch.where(reset, self.N_D, self.n_env)
            start = (reset & hs.at(hs.x0_absorbed, j), hs.at(hs.x0_value, j))
            self.need_reset = self.need_reset & ~reset
        s_env = problem.to_input(self.n_env, self.x, sys_.dt)
        s_P = hs.at(hs.s_P, j) if self.with_pde else None
        with torch.no_grad():  # 3. the actor at [s_env; S_P]
            rows = s_env[:, None] if s_P is None else torch.cat((s_env[:, None], s_P), 1)
            a_rows = self.act(self.phi.detach(), rows)
        pi_env = a_rows[:, 0]
        # 4. exploration: epsilon-uniform, else Gaussian noise on the actor's control
        noisy = torch.clamp(pi_env + self.explore_noise * self.half * hs.at(hs.explore_xi, j),
                            min=self.lo, max=self.hi)
        explore = hs.at(hs.explore_u, j) < self.epsilon
        a = torch.where(explore.unsqueeze(-1), hs.at(hs.a_rand, j), noisy)
        success, n_next, x_next, done = problem.transition(sys_, self.n_env, self.x, a,
                                                           hs.at(hs.xi, j), start=start)
        reward = success.to(self.dtype)
        if not everyone:
            reward = reward * active
            done = done & active
            n_next = torch.where(active, n_next, self.n_env)
            x_next = torch.where(active.unsqueeze(-1), x_next, self.x)
        s_next = problem.to_input(n_next, x_next, sys_.dt)
        self.replay.add(s_env, a, reward, s_next, done, mask=None if everyone else active)  # 5.
        upd = active & (self.replay.size >= self.learning_starts)
        if bool(upd.any()):
            self._update(hs, j, upd, a_rows[:, 1:] if s_P is not None else None, s_P)
        self.epsilon = torch.where(
            active, torch.clamp(self.epsilon * (1.0 - self.eps_decay), min=self.eps_min),
            self.epsilon)
        self.ep_length += active
        self.steps += active
        self.ep_return += reward
        if bool(done.any()):
            self._end_episodes(done, success, self.epsilon)
            self.need_reset = self.need_reset | done
        self.n_env, self.x = n_next, x_next

    def _update(self, hs: _TD3Hot, j, upd: torch.Tensor, u_P, s_P) -> None:
        K = self.K
        s_D, a_D, r_D, s2_D, done_D = self.replay.sample(hs.at(hs.replay_u, j))
        with torch.no_grad():  # 6. the TD target
            eps = torch.clamp(self.target_noise * self.half * hs.at(hs.target_xi, j),
                              min=-self.target_clip * self.half,
                              max=self.target_clip * self.half)
            a2 = torch.clamp(self.act(self.phi_hat, s2_D) + eps, min=self.lo, max=self.hi)
            q2_pair = self.q_pair(self.theta_hat, s2_D, a2)
            q2 = q2_pair.min(0).values if self.target_min else q2_pair.mean(0)
            y = torch.where(done_D, r_D, r_D + q2)
        # 7. both critics: the fused PIRL update of the 2K-member ensemble
        ws = hs.ws
        two = lambda t: torch.cat((t, t))  # noqa: E731  (each member's batch for both twins)
        ws.s_D.copy_(two(torch.cat((s_D, a_D), -1)))
        ws.s_BP[:, :self.nB].copy_(two(hs.at(hs.s_B, j)))
        if s_P is not None:
            ws.s_BP[:, self.nB:].copy_(two(torch.cat((s_P, u_P), -1)))
        ws.greedy(hs.theta)
        terms, grad = fused_terms_and_grad(
            ws, self.system, hs.theta, ws.zg[-1][:, :self.nB], s_D=ws.s_D, a_D=hs.zero_D,
            y_D=two(y), s_P=ws.acts[0][:, ws.p0:ws.p1] if ws.nc else None,
            a_P=hs.zero_P if ws.nc else None, a_B=hs.zero_B,
            target_B=two(hs.at(hs.target_B, j)),
            lam=self.lam, mu=self.mu, u_P=two(u_P) if ws.nc else None)
        upd2 = two(upd)
        self.opt.step(grad, upd2)
        t = terms.double()
        self.ep_loss += 0.5 * (t[:K] + t[K:]) * upd.to(torch.float64).unsqueeze(-1)
        self.ep_updates += upd
        self.updates += upd
        # 8. delayed actor and target updates
        due = upd & (self.updates % self.policy_delay == 0)
        if bool(due.any()):
            phi = self.phi
            (g_phi,) = torch.autograd.grad(self.actor_loss(phi, hs.theta[:K], s_D).sum(), phi)
            self.opt_actor.step(g_phi, due)
            w = (self.eta * due.to(self.dtype)).unsqueeze(-1)
            self.theta_hat.lerp_(hs.theta, two(w))
            self.phi_hat.lerp_(phi.detach(), w)

    # --- state -------------------------------------------------------------------------------
    def _pairs(self, flat: torch.Tensor) -> torch.Tensor:
        """``[2K, ...]`` (twins blockwise) -> ``[K, 2, ...]`` (member first)."""
        return flat.reshape(2, self.K, *flat.shape[1:]).transpose(0, 1).clone()

    def _unpairs(self, pairs) -> torch.Tensor:
        t = torch.as_tensor(np.asarray(pairs))
        return t.transpose(0, 1).reshape(2 * self.K, *t.shape[2:])

    def weight_tree(self, model: EnsembleMLP, theta: torch.Tensor, paired: bool) -> dict:
        tree = {}
        for i, (w, b) in enumerate(model.layers(theta.detach())):
            W, B = w.clone(), b.squeeze(1).clone()
            tree[f"layer{i}"] = ({"W": self._pairs(W), "b": self._pairs(B)} if paired
                                 else {"W": W, "b": B})
        return tree

    def state(self) -> dict:
        oc = self.opt.state_dict()
        return {
            "weights": self.weight_tree(self.critic, self.theta, paired=True),
            "actor": self.weight_tree(self.actor, self.phi, paired=False),
            "target": {"theta": self._pairs(self.theta_hat), "phi": self.phi_hat.clone()},
            "optim": {k: self._pairs(v) for k, v in oc.items()},
            "optim_actor": self.opt_actor.state_dict(),
            "replay": self.replay.state(),
            "rng": self.streams.state(),
            "env": {"n": self.n_env.clone(), "x": self.x.clone(),
                    "need_reset": self.need_reset.clone()},
            "counters": {"epsilon": self.epsilon.clone(),
                         **{k: v.clone() for k, v in self.counters().items()}},
        }

    def load(self, st: dict) -> None:
        w = {f"layer{i}": {"W": self._unpairs(v["W"]), "b": self._unpairs(v["b"])}
             for i, v in enumerate(st["weights"][f"layer{i}"] for i in range(
                 self.critic.num_layers))}
        with torch.no_grad():
            self.theta.copy_(theta_from_weights(w, self.critic))
            self.phi.copy_(theta_from_weights(st["actor"], self.actor))
        # flat arrays of a checkpoint written before the aligned layout are re-laid out
        th = self.critic.from_dense(self._unpairs(st["target"]["theta"])).to(self.dtype)
        ph = self.actor.from_dense(torch.as_tensor(np.asarray(st["target"]["phi"]))
                                   ).to(self.dtype)
        if th.shape != self.theta.shape or ph.shape != self.phi.shape:
            raise ValueError("the target networks' shapes do not match the networks'")
        self.theta_hat, self.phi_hat = th.clone(), ph.clone()
        self.opt.load_state_dict({k: self.critic.from_dense(self._unpairs(v)) if k in ("m", "v")
                                  else self._unpairs(v) for k, v in st["optim"].items()})
        self.opt_actor.load_state_dict(
            {k: self.actor.from_dense(torch.as_tensor(np.asarray(v))) if k in ("m", "v")
             else torch.as_tensor(np.asarray(v)) for k, v in st["optim_actor"].items()})
        self.replay.load(st["replay"])
        self.streams.load(st["rng"])
        env, c = st["env"], st["counters"]
        self.n_env = torch.as_tensor(np.asarray(env["n"])).long().clone()
        self.x = torch.as_tensor(np.asarray(env["x"])).to(self.dtype).clone()
        self.need_reset = torch.as_tensor(np.asarray(env["need_reset"])).bool().clone()
        for t, shape, name in ((self.n_env, (self.K,), "env.n"),
                               (self.x, (self.K, self.n), "env.x"),
                               (self.need_reset, (self.K,), "env.need_reset")):
            if tuple(t.shape) != shape:
                raise ValueError(f"{name} has shape {tuple(t.shape)}, expected {shape}")
        self.epsilon = torch.as_tensor(np.asarray(c["epsilon"])).double().clone()
        self.load_counters(c)


class _TD3Hot(ChunkTables):
    """Per-chunk inputs of every member (:class:`pirl_cli.rng.ChunkTables`) and the critics'
    workspace."""

    def __init__(self, tr: TD3Trainer):
        super().__init__(tr.K, lambda b: _chunk_inputs(tr, b))
        self.theta = tr.theta.detach()
        self.ws = tr.critic.workspace(tr.nB, tr.nP, tr.nD, tr.system.noise_dim, tr.with_pde)
        K2 = 2 * tr.K
        self.zero_D = torch.zeros(K2, tr.nD, dtype=torch.long)
        self.zero_P = torch.zeros(K2, tr.nP, dtype=torch.long)
        self.zero_B = torch.zeros(K2, tr.nB, dtype=torch.long)  # the Q column: index 0
        self.replay_slice = tr.slices["replay"]

    def prepare(self, streams, members) -> None:
        super().prepare(streams, members)
        self.replay_u = streams.buf[:, :, self.replay_slice]


def _box_normals(b: torch.Tensor, C: int, *shape: int) -> torch.Tensor:
    nz = b.reshape(C, 2, -1)
    return normals(nz[:, 0], nz[:, 1]).reshape(C, *shape)


def _chunk_inputs(tr: TD3Trainer, b: torch.Tensor) -> dict[str, torch.Tensor]:
    """One member's per-step inputs from its chunk of uniforms ``b [C, row]``."""
    sys_, sl, C, m = tr.system, tr.slices, b.shape[0], tr.m
    x0 = sys_.omega_D.from_unit(b[:, sl["reset"]])
    absorbed, value = problem.start_status(sys_, x0)
    s_B, target_B = problem.boundary_points(
        sys_, tr.tau, b[:, sl["boundary"]].reshape(C, tr.nB, -1), tr.boundary_eps,
        tr.boundary_lateral)
    a_B = tr.lo + (tr.hi - tr.lo) * b[:, sl["boundary_action"]].reshape(C, tr.nB, m)
    out = {
        "x0": x0, "x0_absorbed": absorbed, "x0_value": value,
        "explore_u": b[:, sl["explore"]].squeeze(-1).double(),
        "a_rand": tr.lo + (tr.hi - tr.lo) * b[:, sl["random_action"]],
        "explore_xi": _box_normals(b[:, sl["explore_noise"]], C, m),
        "xi": _box_normals(b[:, sl["noise"]], C, sys_.noise_dim),
        "s_B": torch.cat((s_B, a_B), -1), "target_B": target_B,
        "target_xi": _box_normals(b[:, sl["target_noise"]], C, tr.nD, m),
    }
    if tr.with_pde:
        out["s_P"] = problem.pde_points(sys_, tr.tau, b[:, sl["pde"]].reshape(C, tr.nP, -1))
    return out
