"""DQN-PIRL: Algorithm 1 (DQN integrated with PINN) for an ensemble of K independent members.

One global step, for every member that still has episodes to do (members are independent runs
with seeds ``seed + k``; nothing couples them but the batched arithmetic; a member that is done
is frozen, see :mod:`pirl_cli.learn.ensemble`):

1. advance each stepping member's stream to its next row of uniforms (:mod:`pirl_cli.learn.rng`);
2. reset members whose episode ended: ``n = N_D``, ``x ~ U(Omega_D)``; a start that is already
   absorbing (outside the safe set, or in the target) has its value, so its one transition is
   terminal with that reward (as Monte Carlo counts it);
3. one no-grad forward of the online network at ``[S_B; S_P; s_k]``: the greedy action for the
   environment and the greedy actions ``a*`` of the collocation points (held constant); the
   collocation points are drawn as ``algorithm.collocation`` says (:mod:`.collocation`:
   uniform, Latin hypercube, replay states with jitter, or a band near ``dC``), and the
   physics weights follow ``algorithm.weight_schedule``;
4. epsilon-greedy action, one Euler--Maruyama step, reward, termination (:mod:`.problem`);
5. store the transition; sample ``S_D`` from the member's replay memory;
6. TD targets from the target network; ``L_D``, ``L_P``, ``L_B`` (:mod:`.losses`), and with
   ``algorithm.physics=bellman`` (or ``both``) the chain's Bellman term ``L_Bel`` in place of
   (or beside) ``L_P`` (:mod:`.bellman`, docs/design.md §9.4);
7. one Adam step on ``L = L_D + lam L_P + mu L_B (+ bellman_weight L_Bel)`` and the soft
   update of the target network, for members that are still training and have
   ``learning_starts`` transitions.
"""

from __future__ import annotations

import numpy as np
import torch

from pirl_cli.learn import collocation as colloc
from pirl_cli.learn import problem
from pirl_cli.learn.bellman import bellman_points, bellman_targets, make_rule
from pirl_cli.learn.ensemble import EnsembleRun, StepInputs, common_chunk_inputs
from pirl_cli.learn.losses import BellmanBlock, fused_terms_and_grad, td_target
from pirl_cli.learn.model import EnsembleMLP, theta_from_weights
from pirl_cli.learn.optim import MaskedAdam
from pirl_cli.learn.replay import EnsembleReplay
from pirl_cli.learn.settings import DQNSettings
from pirl_cli.learn.workspace import JetWorkspace


class DQNTrainer(EnsembleRun):
    """The state of a DQN-PIRL ensemble run, its action choice and its update (the step loop:
    :meth:`pirl_cli.learn.ensemble.EnsembleRun.step`; see the module docstring)."""

    def __init__(self, settings: DQNSettings):
        super().__init__(settings)
        generators = self.member_generators()
        K, system, dtype = self.K, self.system, self.dtype
        n, w = system.state_dim, system.noise_dim
        self.in_dim = 1 + n
        self.model = EnsembleMLP(self.in_dim, list(settings.hidden), system.num_actions,
                                 settings.activation, generators, dtype=dtype,
                                 input_map=settings.input_map())
        self.theta = self.model.theta
        self.theta_hat = self.theta.detach().clone()
        self.opt = MaskedAdam(self.theta, lr=settings.lr)
        self.replay = EnsembleReplay(K, settings.replay_capacity, self.in_dim, dtype)
        # the physics term (docs/design.md §1.2 and §9.4): the PDE residual, the chain's
        # Bellman residual, or both; physics=pde (the paper's) leaves the run as it was
        self.physics = settings.physics
        self.with_bellman = self.physics in ("bellman", "both")
        if self.physics == "bellman":
            self.with_pde = False
        self.nBel = settings.batch_bellman if self.with_bellman else 0
        sizes = {"reset": n, "explore": 1, "action": 1, "noise": 2 * w, "replay": self.nD,
                 "pde": self.nP * (1 + n), "boundary": self.nB * (2 + n)}
        if self.with_bellman:  # appended: the other blocks keep their place in the row
            sizes["bellman"] = self.nBel * (1 + n)
            # the rule along dC's nearest face (w - 1 directions; the normal one is the
            # truncated-normal Gauss rule of bellman_nodes nodes: pirl_cli.learn.bellman)
            self.bellman_rule = make_rule(settings.bellman_rule, settings.bellman_nodes, w - 1)
            self.n_tau = int(round(self.tau / system.dt))  # whole (validate_train)
            self.bellman_sum = torch.zeros(K, dtype=torch.float64)  # raw term, summed
        # where the physics terms are imposed (pirl_cli.learn.collocation): a mode other than
        # uniform appends its further uniforms, so uniform's row is what it was
        self.colloc = settings.collocation
        R = settings.collocation_band_candidates
        self.nb_P = colloc.n_band(self.nP, settings.collocation_band_fraction)
        self.nb_Bel = colloc.n_band(self.nBel, settings.collocation_band_fraction)
        if self.colloc != "uniform":
            if self.with_pde:
                sizes["pde_extra"] = colloc.extra_uniforms(self.colloc, self.nP, 1 + n,
                                                           self.nb_P, R)
            if self.with_bellman:
                sizes["bellman_extra"] = colloc.extra_uniforms(self.colloc, self.nBel, 1 + n,
                                                               self.nb_Bel, R)
            sizes = {k: v for k, v in sizes.items() if v}
        self._lay_out_row(sizes, generators)
        self.actions = system.actions.to(dtype)
        self.A = system.num_actions
        self.boundary_all = settings.boundary_all_actions
        self.double_q = settings.double_q
        self._set_lr()

    def _set_lr(self) -> None:
        self.opt.lr = self.lr_now()

    # ------------------------------------------------------------------------------------
    def _make_step_inputs(self) -> DQNStepInputs:
        return DQNStepInputs(self)

    def choose_action(self, inputs: DQNStepInputs, row):
        """3. one no-grad forward at ``[S_B; S_P; s]``: the greedy action of every member and
        the greedy actions ``a*`` of the collocation points (held constant); 4. epsilon-greedy.
        """
        workspace = inputs.workspace
        # s = problem.to_input(steps_left, x, dt), written into the network's input rows
        torch.mul(self.steps_left.to(self.dtype), self.system.dt, out=inputs.s_env_h)
        inputs.s_env_x.copy_(self.x)
        workspace.s_BP.copy_(inputs.at(inputs.s_BP, row))
        if self.colloc == "replay":
            self._replay_collocation(inputs, row)
        q_greedy = workspace.greedy(inputs.theta)  # no gradient through the argmax
        workspace.greedy_actions(q_greedy)
        explore = inputs.at(inputs.explore_u, row) < self.epsilon
        a = torch.where(explore, inputs.at(inputs.a_rand, row), workspace.a_env)
        return workspace.s_env, a, self.actions[a]

    def _replay_collocation(self, inputs: DQNStepInputs, row) -> None:
        """``algorithm.collocation=replay``: the collocation states of this step from each
        member's replay memory as it is now (:func:`pirl_cli.learn.collocation.replay_points`),
        written over the uniform ones of the workspace's rows (those stay where a memory is
        empty)."""
        ws, nB, nBel = inputs.workspace, self.nB, self.nBel
        states, size = self.replay.s[..., 1:], self.replay.size
        jitter = self.settings.collocation_jitter
        if self.with_bellman:
            rows = ws.s_BP[:, nB:nB + nBel, 1:]
            x = colloc.replay_points(self.system, states, size, inputs.at(inputs.bel_idx, row),
                                     inputs.at(inputs.bel_jit, row), jitter, rows)
            rows.copy_(x)
            inputs.bel_x_now = x
        if self.with_pde:
            rows = ws.s_BP[:, nB + nBel:, 1:]
            rows.copy_(colloc.replay_points(self.system, states, size,
                                            inputs.at(inputs.pde_idx, row),
                                            inputs.at(inputs.pde_jit, row), jitter, rows))

    def _weights(self) -> tuple[float | torch.Tensor, float | torch.Tensor]:
        """The physics weights of this update, ``(lam, bellman_weight)``: constant, or per
        member times the schedule's factor at its update count
        (:func:`pirl_cli.learn.collocation.schedule_factor`)."""
        st = self.settings
        fac = colloc.schedule_factor(st.weight_schedule, self.updates,
                                     st.weight_schedule_center, st.weight_schedule_width)
        if fac is None:
            return self.lam, st.bellman_weight
        return (self.lam * fac).to(self.dtype), (st.bellman_weight * fac).to(self.dtype)

    def update(self, inputs: DQNStepInputs, row, upd: torch.Tensor, everyone: bool) -> None:
        """5. sample ``S_D``; 6. the TD targets, ``L_D``, ``L_P``, ``L_B``; 7. one Adam step
        and the soft update of the target network, for the members ``upd``."""
        workspace = inputs.workspace
        s_D, a_D, r_D, s2_D, done_D = self.replay.sample(inputs.at(inputs.replay_u, row))
        # 6. TD target from the target network
        q_online = (self.model.forward_layers(inputs.online_layers(self), s2_D) if self.double_q
                    else None)
        y_D = td_target(self.model.forward_layers(inputs.target_layers(self), s2_D), r_D, done_D,
                        q_online, self.settings.clip_targets)
        lam, bel_weight = self._weights()
        block = self._bellman_block(inputs, row, bel_weight) if self.with_bellman else None
        terms, grad = fused_terms_and_grad(
            workspace, self.system, inputs.theta, inputs.q_B, s_D=s_D, a_D=a_D, y_D=y_D,
            s_P=inputs.s_P_rows, a_P=workspace.a_P if workspace.nc else None,
            a_B=None if self.boundary_all else inputs.a_B,
            target_B=inputs.at(inputs.target_B, row), lam=lam, mu=self.mu,
            bellman=block)
        if block is not None:
            self.bellman_sum += block.term.double() * upd.to(torch.float64)
        # 7. members are independent: the gradient of the sum is each member's own gradient
        self.opt.step(grad, upd, everyone=everyone)
        bel = None if block is None else block.term
        if everyone:
            self.theta_hat.lerp_(inputs.theta, self.eta)
            self.add_losses(terms, bel, None)
            self.ep_updates += 1
            self.updates += 1
        else:
            w = (self.eta * upd.to(self.theta.dtype)).unsqueeze(-1)
            self.theta_hat.lerp_(inputs.theta, w)
            self.add_losses(terms, bel, upd)
            self.ep_updates += upd
            self.updates += upd

    def _bellman_block(self, inputs: DQNStepInputs, row, weight) -> BellmanBlock:
        """The Bellman term's targets at this step's collocation points (no gradient), from
        the target network (``algorithm.bellman_network=target``) or the online one."""
        layers = (inputs.online_layers(self) if self.settings.bellman_network == "online"
                  else inputs.target_layers(self))
        dt, clip = self.system.dt, self.settings.clip_targets

        def v_next(m: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
            s = torch.cat(((m.to(y.dtype) * dt).unsqueeze(-1), y), dim=-1)  # problem.to_input
            # the inference forward (tanh on sigmoids, within ~5e-7 of torch.tanh's; 4.4x
            # faster on B A J = 4000 rows per member): a target, no gradient through it; max's
            # values, the same numbers as amax, in a third of its time on [8, 4000, 25]
            with torch.no_grad():
                v = self.model.forward_layers(layers, s, fast=True).max(dim=-1).values
            return v.clamp_(0.0, 1.0) if clip else v  # algorithm.clip_targets (td_target)

        x = inputs.bel_x_now if self.colloc == "replay" else inputs.at(inputs.bel_x, row)
        y, valid = bellman_targets(self.system, inputs.at(inputs.bel_steps, row), x,
                                   self.bellman_rule, v_next,
                                   normal_nodes=self.settings.bellman_nodes)
        return BellmanBlock(y, valid, weight)

    # --- state for checkpoints ----------------------------------------------------------
    def state(self) -> dict:
        return {
            "weights": self.weight_tree(),
            "target": {"theta": self.theta_hat.clone()},
            "optim": self.opt.state_dict(),
            "replay": self.replay.state(),
            "rng": self.streams.state(),
            **self.env_state(),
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
        self.load_env_state(st)


# --- hot-path helpers (DQNTrainer.choose_action / DQNTrainer.update) ----------------------
class DQNStepInputs(StepInputs):
    """The step inputs of DQN-PIRL (:class:`pirl_cli.learn.ensemble.StepInputs`: the per-step tables
    of each member's chunk of uniforms, here with the random actions ``a_rand`` and the
    boundary and collocation points ``s_BP`` stacked as the network's input rows), the network
    workspace, and layer views of the (in-place updated) parameters."""

    def __init__(self, tr: DQNTrainer):
        super().__init__(tr, lambda b: _chunk_inputs(tr, b))
        self.theta = tr.theta.detach()  # shares storage: sees the optimiser's in-place steps
        # the Bellman term's collocation states ride along as extra boundary rows
        self.workspace = ws = JetWorkspace(tr.model, tr.nB + tr.nBel, tr.nP, tr.nD,
                                           tr.system.noise_dim, tr.with_pde)
        self.s_env_h, self.s_env_x = ws.s_env[:, 0], ws.s_env[:, 1:]
        self.q_B = ws.zg[-1][:, :tr.nB + tr.nBel]
        self.a_B = ws.a_B[:, :tr.nB] if tr.nBel else ws.a_B
        self.s_P_rows = ws.acts[0][:, ws.p0:ws.p1] if ws.nc else None
        # views of the online parameters (shared storage: they see the optimiser's steps)
        self._online_layers = tr.model.layers(self.theta)
        self.folded = tr.model.input_map is not None  # then layer 0 is recomputed every time
        self._hat_src, self._hat_layers = None, None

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
    out = common_chunk_inputs(tr, b)
    s_B = out.pop("s_B")
    if tr.with_bellman:
        u = _colloc_unit(tr, b, "bellman", tr.nBel, tr.nb_Bel, out, "bel")
        steps, s_bel = bellman_points(tr.system, tr.n_tau, u)
        out["bel_steps"], out["bel_x"] = steps, s_bel[..., 1:]
        s_B = torch.cat((s_B, s_bel), dim=1)
    if tr.with_pde:
        s_P = out.pop("s_P")
        if tr.colloc in ("lhs", "boundary"):
            s_P = problem.pde_points(tr.system, tr.tau,
                                     _colloc_unit(tr, b, "pde", tr.nP, tr.nb_P, out, "pde"))
        elif tr.colloc == "replay":
            _colloc_unit(tr, b, "pde", tr.nP, tr.nb_P, out, "pde")
        s_B = torch.cat((s_B, s_P), dim=1)
    out["a_rand"] = torch.clamp((b[:, tr.slices["action"]].squeeze(-1) * tr.A).long(),
                                max=tr.A - 1)
    out["s_BP"] = s_B
    return out


def _colloc_unit(tr: DQNTrainer, b: torch.Tensor, block: str, m: int, nb: int, out: dict,
                 prefix: str) -> torch.Tensor:
    """A collocation block's points in unit coordinates ``[C, m, 1 + n]`` from one member's
    chunk ``b [C, row]`` (:func:`pirl_cli.learn.collocation.unit_points`); for ``replay`` the
    uniform ones, and the index uniforms and jitter normals of the step's replay draws go to
    ``out[prefix + "_idx"]``, ``out[prefix + "_jit"]``."""
    C = b.shape[0]
    u = b[:, tr.slices[block]].reshape(C, m, -1)
    if tr.colloc == "uniform":
        return u
    extra = b[:, tr.slices[block + "_extra"]] if block + "_extra" in tr.slices else None
    if tr.colloc == "replay":
        out[prefix + "_idx"], out[prefix + "_jit"] = colloc.replay_draws(
            extra, m, tr.system.state_dim)
        return u
    st = tr.settings
    return colloc.unit_points(tr.colloc, tr.system, u, extra,
                              band_fraction=st.collocation_band_fraction,
                              band_steps=st.collocation_band_steps)
