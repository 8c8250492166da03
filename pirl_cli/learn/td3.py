"""TD3-PIRL: an actor-critic PIRL for continuous control boxes (issue 13), for an ensemble of K
independent members, on the same footing as DQN-PIRL (:mod:`pirl_cli.learn.dqn`).

Per member: an actor ``pi(s)``, an MLP ``[h, x] -> R^m`` squashed into the system's control box
(``u = c + r tanh(z)``, centre ``c``, half-width ``r``), twin critics ``Q_1, Q_2([h, x, a])``
and target copies of all three (Fujimoto et al. 2018, TD3). One global step, for every member
still training (finished members are frozen, :mod:`pirl_cli.learn.ensemble`):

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
   ``N`` steps of an episode instead of fading with a discount; ``blend`` a weighted sum of
   the two, :meth:`TD3Trainer._twins`); ``algorithm.target_max=grid``
   (issue 23) takes ``max_{a'} min_i Qhat_i(s', a')`` over ``a'`` and a product grid of
   ``target_levels`` values per control input (QT-Opt-style: the target follows the box's
   best action, not the lagging actor's); ``algorithm.clip_targets`` clips the bootstrapped
   value to ``[0, 1]``;
7. one Adam step of both critics on ``L = L_D + lam L_P + mu L_B``: ``L_P`` the PDE residual of
   each critic at ``S_P`` with ``a* = pi(s)`` held constant (tangents zero on the action input:
   the operator of the DQN variant, the 1/2 on the trace, the action value in the drift and
   diffusion), ``L_B`` the boundary conditions at ``S_B`` on actions drawn uniformly from the box
   (they hold for every action; ``algorithm.pde_action=grid``, issue 23: ``a*`` the best of
   ``pi(s)`` and the target grid for the member's online ``Q_1``, the HJB operator's sup over
   the box rather than the lagging actor's control); computed by the same fused forward-mode
   workspace as the DQN; ``algorithm.physics=bellman`` (or ``both``, issue 23) the chain's
   Bellman residual of :mod:`pirl_cli.learn.bellman` instead of (or beside) ``L_P``: at
   points ``(n dt, x)`` with a control ``a`` drawn uniformly from the box, ``Q_i(n dt, x, a) -
   E_xi[g(n - 1, x'(x, a, xi))]`` for both twins, ``V'`` the target value of step 6 at the
   target actor's control (without smoothing noise; the best of it and the grid with
   ``target_max=grid``); the same rule and face treatment as DQN-PIRL's
   (:class:`pirl_cli.learn.workspace.JetWorkspace` with one output and inputs ``[h, x, a]``);
8. every ``policy_delay``-th update of a member: one Adam step of its actor on
   ``-mean Q_1(s, pi(s)) + beta mean relu(|z| - z_max)^2`` over ``S_D`` (autograd through
   ``Q_1``'s input; ``z`` the actor's output before the squash, ``beta =
   algorithm.presquash_penalty``, ``z_max = algorithm.presquash_max``), and the soft update of
   the target actor and critics (``eta``). The penalty is zero while ``|z| <= z_max`` (``tanh(3)
   = 0.995``: the box's edge stays reachable, as a bang-bang optimum needs). Without it an actor
   that an early critic pushes into a corner of the box stays there: ``tanh'(z)`` vanishes, and
   so does the critic's gradient through it (measured on planar: |z| of 5 to 16 at 95-100% of
   the states, every member's policy a constant corner). ``algorithm.actor_greedy = kappa > 0``
   adds ``kappa mean_s 1[Q_1(s, a_g) > Q_1(s, pi(s))] |(pi(s) - a_g) / r|^2``, a pull toward
   the grid's best control ``a_g`` for ``Q_1`` (:meth:`TD3Trainer._greedy_pull`);
   ``algorithm.actor_states = data_bellman`` takes the actor's loss over ``S_D`` and the step's
   Bellman points in C (:meth:`TD3Trainer.actor_states`: ``S_D``'s ``h`` is at most ``tau_D``).

The shipped defaults (``conf/algorithm/td3_pirl.yaml``, issue 23) take the second branch of
each choice: the Bellman term instead of ``L_P`` and no ``L_B`` (``mu = 0``), the grid's max of
the twins' mean, clipped, and ``eta = 5e-3``; the steps above read the same either way.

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

from pirl_cli.learn import problem
from pirl_cli.learn.bellman import bellman_points, bellman_targets, make_rule
from pirl_cli.learn.controls import control_grid, squash
from pirl_cli.learn.ensemble import EnsembleRun, StepInputs, common_chunk_inputs
from pirl_cli.learn.layout import padded_outputs
from pirl_cli.learn.losses import BellmanBlock, fused_terms_and_grad
from pirl_cli.learn.model import EnsembleMLP, theta_from_weights
from pirl_cli.learn.optim import MaskedAdam
from pirl_cli.learn.replay import EnsembleReplay
from pirl_cli.learn.rng import normals
from pirl_cli.learn.settings import TD3Settings
from pirl_cli.learn.workspace import JetWorkspace

VALUES = ("min", "mean")


def _mean(v: torch.Tensor, weight: torch.Tensor | None) -> torch.Tensor:
    """``v [K, B]``'s mean over ``B`` per member, or its ``weight``-weighted mean (a member
    whose weights are all zero gets 0)."""
    if weight is None:
        return v.mean(-1)
    return (v * weight).sum(-1) / weight.sum(-1).clamp(min=1.0)


class TD3Trainer(EnsembleRun):
    """The state of a TD3-PIRL ensemble run and its step (see the module docstring)."""

    def __init__(self, settings: TD3Settings):
        super().__init__(settings)
        generators = self.member_generators()
        K, system, dtype = self.K, self.system, self.dtype
        n, w, m = system.state_dim, system.noise_dim, system.control_dim
        self.state_dim, self.control_dim = n, m
        self.s_dim, self.in_dim = 1 + n, 1 + n + m
        hidden, act = list(settings.hidden), settings.activation
        # twin critics: [Q_1 of every member | Q_2 of every member]; then the actors
        self.critic = EnsembleMLP(self.in_dim, hidden, padded_outputs(1), act,
                                  generators + generators, dtype=dtype,
                                  input_map=settings.input_map(control=True))
        self.actor = EnsembleMLP(self.s_dim, hidden, padded_outputs(m), act, generators,
                                 dtype=dtype, input_map=settings.input_map())
        self.theta = self.critic.theta  # [2K, P]
        self.phi = self.actor.theta  # [K, P_a]
        self.theta_hat = self.theta.detach().clone()
        self.phi_hat = self.phi.detach().clone()
        self.opt = MaskedAdam(self.theta, lr=settings.lr)
        self.actor_lr = settings.actor_lr
        self.opt_actor = MaskedAdam(self.phi, lr=self.actor_lr)
        self.policy_delay = settings.policy_delay
        self.target_min_weight = settings.target_min_weight  # beta of _twins
        self.z_penalty = settings.presquash_penalty
        self.z_max = settings.presquash_max
        self.greedy_pull = settings.actor_greedy  # kappa of _greedy_pull (0: none)
        self.actor_bellman_states = settings.actor_bellman_states  # see actor_states
        box = system.control_box.to(dtype)
        self.lo, self.hi = box[:, 0], box[:, 1]
        self.centre, self.half = (self.hi + self.lo) / 2, (self.hi - self.lo) / 2
        self.explore_noise = settings.explore_noise
        self.target_noise, self.target_clip = settings.target_noise, settings.target_noise_clip
        # target_max = grid: the candidate a' of the TD target beside the target actor's, a
        # product grid of the box [G, m] (None: the actor's a' only, TD3)
        self.target_grid = (control_grid(self.lo, self.hi, settings.target_levels)
                            if settings.target_levels else None)
        self.target_max_grid = settings.target_max_grid
        self.pde_grid = settings.pde_grid  # pde_action = grid: a* the best of pi(s) and it
        self.replay = EnsembleReplay(K, settings.replay_capacity, self.s_dim, dtype,
                                     action_dim=m)
        # the physics term: the PDE at a*, the chain's Bellman residual (issue 23: at points
        # (n dt, x) with a control drawn uniformly from the box, learn/bellman.py), or both
        self.physics = settings.physics
        self.with_bellman = self.physics in ("bellman", "both")
        if self.physics == "bellman":
            self.with_pde = False
        self.nBel = settings.batch_bellman if self.with_bellman else 0
        sizes = {"reset": n, "explore": 1, "random_action": m, "explore_noise": 2 * m,
                 "noise": 2 * w, "replay": self.nD, "pde": self.nP * (1 + n),
                 "boundary": self.nB * (2 + n), "boundary_action": self.nB * m,
                 "target_noise": self.nD * 2 * m}
        if self.with_bellman:  # appended: the other blocks keep their place in the row
            sizes["bellman"] = self.nBel * (1 + n)
            sizes["bellman_action"] = self.nBel * m
            self.bellman_rule = make_rule(settings.bellman_rule, settings.bellman_nodes, w - 1)
            self.n_tau = int(round(self.tau / system.dt))  # whole (validate_train)
        self._lay_out_row(sizes, generators)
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
        return squash(self.actor(s, phi)[..., :self.control_dim], self.centre, self.half)

    def q_pair(self, theta: torch.Tensor, s: torch.Tensor, a: torch.Tensor,
               fast: bool = False) -> torch.Tensor:
        """``[Q_1, Q_2]([s, a])``: ``[2, K, B]`` for ``s [K, B, 1 + n]``, ``a [K, B, m]``
        (``fast``: the inference forward, no gradient, :meth:`EnsembleMLP.forward_layers`)."""
        inp = torch.cat((s, a), dim=-1)
        return self.critic(torch.cat((inp, inp)), theta, fast)[..., 0].view(2, self.K, -1)

    def target_value(self, s2: torch.Tensor, a2: torch.Tensor,
                     theta: torch.Tensor | None = None) -> torch.Tensor:
        """The TD target's bootstrapped value ``[K, B]`` at ``s2 [K, B, 1 + n]``: the target
        twins' min (or mean, ``target_q``) at the smoothed target action ``a2 [K, B, m]``
        (TD3), or with ``target_max = grid`` the largest of that value over ``a2`` and the
        grid of the box, ``max_{a'} min_i Qhat_i(s', a')`` (QT-Opt-style: the target then
        follows the box's best action rather than the actor's, which lags the critic).

        A target, no gradient through it: the critics run their inference forward (tanh on
        sigmoids, within ~5e-7 of ``torch.tanh``'s, as DQN-PIRL's Bellman targets), which
        halved a TD3-PIRL step with the grid target and the Bellman term (``torch.tanh`` was
        46% of its profile)."""
        theta = self.theta_hat if theta is None else theta  # the target twins by default
        if not self.target_max_grid:
            q = self.q_pair(theta, s2, a2, fast=True)
            v = self._twins(q)
        else:
            q = self._on_grid(s2, a2, lambda s, a: self.q_pair(theta, s, a, fast=True))
            v = self._twins(q).max(-1).values
        # algorithm.clip_targets: [0, 1], the range of the probability (learn/losses.td_target)
        return v.clamp_(0.0, 1.0) if self.settings.clip_targets else v

    def _twins(self, q: torch.Tensor) -> torch.Tensor:
        """The target twins' value from ``q [2, ...]``: ``beta min_i q_i + (1 - beta) mean_i q_i``
        (``algorithm.target_q``; WD3's weighted target, He & Hou 2020). ``beta = 1`` is TD3's
        clipped double Q (an underestimate that compounds over the undiscounted steps), ``beta
        = 0`` the mean (with the grid's max over a noisy critic, an overestimate); the two ends
        keep their own exact operations, so their runs are bit for bit those before the blend."""
        beta = self.target_min_weight
        if beta == 1.0:
            return q.min(0).values
        if beta == 0.0:
            return q.mean(0)
        return beta * q.min(0).values + (1.0 - beta) * q.mean(0)

    def _candidates(self, a: torch.Tensor) -> torch.Tensor:
        """The candidate actions per state: ``a [K, B, m]`` first, then the grid's ``G``:
        ``[K, B, G + 1, m]``."""
        K, B, _ = a.shape
        return torch.cat((a[:, :, None], self.target_grid.expand(K, B, *self.target_grid.shape)),
                         2)

    def _on_grid(self, s: torch.Tensor, a: torch.Tensor, q_fn) -> torch.Tensor:
        """``q_fn`` at ``s [K, B, 1 + n]`` for every candidate action (:meth:`_candidates`):
        ``[..., K, B, G + 1]`` (one call on ``B (G + 1)`` rows)."""
        K, B, d = s.shape
        cand = self._candidates(a)
        J, m = cand.shape[2], cand.shape[3]
        s_rep = s[:, :, None].expand(K, B, J, d).reshape(K, B * J, d)
        q = q_fn(s_rep, cand.reshape(K, B * J, m))
        return q.reshape(*q.shape[:-1], B, J)

    def pde_controls(self, s_P: torch.Tensor, pi_P: torch.Tensor) -> torch.Tensor:
        """The controls ``a* [K, nP, m]`` at which the PDE residual is imposed: the actor's
        ``pi(s)`` (TD3-PIRL), or with ``pde_action = grid`` (issue 23) the best of it and the
        grid for each member's online ``Q_1`` (the critic its actor ascends): the HJB operator's
        sup over the box, not the value of an actor that lags the critic."""
        if not self.pde_grid:
            return pi_P
        return self._best_for_q1(s_P, pi_P, self.theta[:self.K].detach())[0]

    def _best_for_q1(self, s: torch.Tensor, a: torch.Tensor, theta_q1: torch.Tensor
                     ) -> tuple[torch.Tensor, torch.Tensor]:
        """The best of the controls ``a [K, B, m]`` and the grid for each member's ``Q_1``
        (parameters ``theta_q1 [K, P]``, the inference forward) at ``s [K, B, 1 + n]``: the
        controls ``[K, B, m]`` and their candidate index ``[K, B]`` (0: ``a`` itself; ties:
        ``a``, then the lowest grid index)."""
        q1 = self._on_grid(s, a, lambda x, c: self.critic(
            torch.cat((x, c), -1), theta_q1, True)[..., 0])  # [K, B, G + 1]
        best = q1.argmax(-1)
        return self._candidates(a).gather(
            2, best[:, :, None, None].expand(-1, -1, 1, self.control_dim))[:, :, 0], best

    def actor_loss(self, phi: torch.Tensor, theta_q1: torch.Tensor, s: torch.Tensor,
                   weight: torch.Tensor | None = None) -> torch.Tensor:
        """Each member's actor loss ``[K]``: ``-mean_s Q_1(s, pi(s)) + beta mean relu(|z| -
        z_max)^2`` (``z`` the pre-squash output; step 8 of the module docstring), plus the
        greedy pull (``actor_greedy``). ``weight [K, B]`` (optional, 0 or 1): the means over
        the states it marks (the penalty's over all of them)."""
        z = self.actor(s, phi)[..., :self.control_dim]
        pi = squash(z, self.centre, self.half)
        loss = -_mean(self.critic(torch.cat((s, pi), -1), theta_q1)[..., 0], weight)
        if self.z_penalty > 0:  # keep the actor out of tanh's flat tails
            excess = torch.relu(z.abs() - self.z_max)
            loss = loss + self.z_penalty * excess.square().mean((-2, -1))
        if self.greedy_pull > 0:
            loss = loss + self.greedy_pull * self._greedy_pull(theta_q1, s, pi, weight)
        return loss

    def actor_states(self, inputs: TD3StepInputs, row, s_D: torch.Tensor
                     ) -> tuple[torch.Tensor, torch.Tensor | None]:
        """The states of the actor's loss and their weights: ``S_D`` (``actor_states =
        data``), or ``S_D`` and this step's Bellman points ``(n dt, x)``, weighted ``1[x in C,
        n >= 1]`` (``data_bellman``). Why: ``S_D``'s remaining horizon is at most ``tau_D``
        (the episodes' length), so with ``tau_D < tau`` (cart-pole: 1 against 2) the actor at
        ``h > tau_D`` is never trained and extrapolates, while the critic is trained there by
        the Bellman term."""
        if not self.actor_bellman_states:
            return s_D, None
        steps, x = inputs.at(inputs.bel_steps, row), inputs.at(inputs.bel_x, row)
        s_bel = problem.to_input(steps, x, self.system.dt)
        w_bel = (self.system.is_safe(x) & (steps >= 1)).to(s_D.dtype)
        return (torch.cat((s_D, s_bel), 1),
                torch.cat((torch.ones(s_D.shape[:2], dtype=s_D.dtype), w_bel), 1))

    def _greedy_pull(self, theta_q1: torch.Tensor, s: torch.Tensor, pi: torch.Tensor,
                     weight: torch.Tensor | None = None) -> torch.Tensor:
        """The actor's greedy pull ``[K]`` (``algorithm.actor_greedy``): ``mean_s 1[Q_1(s,
        a_g) > Q_1(s, pi(s))] |(pi(s) - a_g) / r|^2`` with ``a_g`` the grid's best control for
        the member's online ``Q_1`` (no gradient through ``a_g`` or the indicator).

        Why: with ``target_max = grid`` the critics' targets are the value of the best of the
        actor's control and the grid's, so the critic estimates that greedy policy, while the
        actor ascends ``Q_1`` only locally and can sit on a lower local maximum of ``Q_1(s,
        .)`` for good (measured on cart-pole, tuning seeds 0-3: each member's greedy policy
        over the actor and the 11-level grid 0.66-0.75 on sample1000 against its actor's
        0.39-0.66). The pull moves the actor to the grid's best where that is better, and the
        ascent refines it between grid points; a member's actor then is the policy its critic
        values (the conditional cross-entropy idea of Neumann et al. 2023, "Greedy
        actor-critic", with the grid as the proposal)."""
        with torch.no_grad():
            a_g, best = self._best_for_q1(s, pi, theta_q1.detach())
            better = (best > 0).to(pi.dtype)  # [K, B]: the grid beats the actor
        gap = ((pi - a_g) / self.half).square().sum(-1)  # [K, B]
        return _mean(better * gap, weight)

    # --- the action choice and the update (the step loop: EnsembleRun.step) ---------------
    def _make_step_inputs(self) -> TD3StepInputs:
        return TD3StepInputs(self)

    def choose_action(self, inputs: TD3StepInputs, row):
        """3. the actor at the state and at the collocation points ``S_P`` (no gradient);
        4. with probability epsilon a uniform control from the box, else ``pi(s)`` plus
        Gaussian noise, clipped to the box."""
        s_env = problem.to_input(self.steps_left, self.x, self.system.dt)
        s_P = inputs.at(inputs.s_P, row) if self.with_pde else None
        with torch.no_grad():  # 3. the actor at [s_env; S_P]
            rows = s_env[:, None] if s_P is None else torch.cat((s_env[:, None], s_P), 1)
            a_rows = self.act(self.phi.detach(), rows)
        pi_env = a_rows[:, 0]
        # the PDE loss holds a* = pi(s) of this step's collocation points constant
        inputs.pde_points = s_P
        inputs.pde_controls = (self.pde_controls(s_P, a_rows[:, 1:]) if s_P is not None
                               else None)
        # 4. exploration: epsilon-uniform, else Gaussian noise on the actor's control
        noisy = torch.clamp(pi_env + self.explore_noise * self.half
                            * inputs.at(inputs.explore_xi, row), min=self.lo, max=self.hi)
        explore = inputs.at(inputs.explore_u, row) < self.epsilon
        a = torch.where(explore.unsqueeze(-1), inputs.at(inputs.a_rand, row), noisy)
        return s_env, a, a

    def update(self, inputs: TD3StepInputs, row, upd: torch.Tensor, everyone: bool) -> None:
        """5. sample ``S_D``; 6. the TD target; 7. both critics; 8. the delayed actor and
        target updates (the module docstring), for the members ``upd``."""
        self._update(inputs, row, upd, inputs.pde_controls, inputs.pde_points)

    def _update(self, inputs: TD3StepInputs, row, upd: torch.Tensor, u_P, s_P) -> None:
        K = self.K
        s_D, a_D, r_D, s2_D, done_D = self.replay.sample(inputs.at(inputs.replay_u, row))
        with torch.no_grad():  # 6. the TD target
            eps = torch.clamp(self.target_noise * self.half * inputs.at(inputs.target_xi, row),
                              min=-self.target_clip * self.half,
                              max=self.target_clip * self.half)
            a2 = torch.clamp(self.act(self.phi_hat, s2_D) + eps, min=self.lo, max=self.hi)
            y = torch.where(done_D, r_D, r_D + self.target_value(s2_D, a2))
        # 7. both critics: the fused PIRL update of the 2K-member ensemble
        work = inputs.workspace
        two = lambda t: torch.cat((t, t))  # noqa: E731  (each member's batch for both twins)
        nBB = self.nB + self.nBel  # the boundary rows, then the Bellman term's
        work.s_D.copy_(two(torch.cat((s_D, a_D), -1)))
        work.s_BP[:, :nBB].copy_(two(inputs.at(inputs.s_B, row)))
        if s_P is not None:
            work.s_BP[:, nBB:].copy_(two(torch.cat((s_P, u_P), -1)))
        block = self._bellman_block(inputs, row, two) if self.with_bellman else None
        work.greedy(inputs.theta)
        terms, grad = fused_terms_and_grad(
            work, self.system, inputs.theta, work.zg[-1][:, :nBB], s_D=work.s_D,
            a_D=inputs.zero_D, y_D=two(y),
            s_P=work.acts[0][:, work.p0:work.p1] if work.nc else None,
            a_P=inputs.zero_P if work.nc else None, a_B=inputs.zero_B,
            target_B=two(inputs.at(inputs.target_B, row)),
            lam=self.lam, mu=self.mu, u_P=two(u_P) if work.nc else None, bellman=block)
        upd2 = two(upd)
        self.opt.step(grad, upd2)
        t = terms.double()
        bel = None if block is None else 0.5 * (block.term[:K] + block.term[K:]).double()
        self.add_losses(0.5 * (t[:K] + t[K:]), bel, upd)  # the twins' mean
        self.ep_updates += upd
        self.updates += upd
        # 8. delayed actor and target updates
        due = upd & (self.updates % self.policy_delay == 0)
        if bool(due.any()):
            phi = self.phi
            s_A, w_A = self.actor_states(inputs, row, s_D)
            (g_phi,) = torch.autograd.grad(
                self.actor_loss(phi, inputs.theta[:K], s_A, w_A).sum(), phi)
            self.opt_actor.step(g_phi, due)
            w = (self.eta * due.to(self.dtype)).unsqueeze(-1)
            self.theta_hat.lerp_(inputs.theta, two(w))
            self.phi_hat.lerp_(phi.detach(), w)

    def _bellman_block(self, inputs: TD3StepInputs, row, two) -> BellmanBlock:
        """The Bellman term's targets (no gradient) at this step's points ``(n dt, x)`` with
        their controls ``a`` from the box: ``E_xi[g(n - 1, x'(x, a, xi))]`` with ``V' =`` the
        target value of :meth:`target_value` at the target actor's control (or the best of it
        and the grid, ``target_max = grid``), or the online twins' with ``bellman_network =
        online``; the same target for both twins, on their output column 0."""
        online = self.settings.bellman_network == "online"
        theta, phi = ((self.theta.detach(), self.phi.detach()) if online
                      else (self.theta_hat, self.phi_hat))
        dt = self.system.dt

        def v_next(m: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
            s = torch.cat(((m.to(y.dtype) * dt).unsqueeze(-1), y), dim=-1)  # problem.to_input
            with torch.no_grad():
                return self.target_value(s, self.act(phi, s), theta)

        ys, valid = bellman_targets(self.system, inputs.at(inputs.bel_steps, row),
                                    inputs.at(inputs.bel_x, row), self.bellman_rule, v_next,
                                    normal_nodes=self.settings.bellman_nodes,
                                    controls=inputs.at(inputs.bel_a, row).unsqueeze(2))
        return BellmanBlock(two(ys), two(valid), self.settings.bellman_weight, columns=1)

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
            **self.env_state(),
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
        self.load_env_state(st)


class TD3StepInputs(StepInputs):
    """The step inputs of TD3-PIRL (:class:`pirl_cli.learn.ensemble.StepInputs`: the per-step tables
    of each member's chunk of uniforms), the critics' workspace, and this step's collocation
    points with the actor's controls there (set by :meth:`TD3Trainer.choose_action`)."""

    def __init__(self, tr: TD3Trainer):
        super().__init__(tr, lambda b: _chunk_inputs(tr, b))
        self.theta = tr.theta.detach()
        self.workspace = JetWorkspace(tr.critic, tr.nB + tr.nBel, tr.nP, tr.nD,
                                      tr.system.noise_dim, tr.with_pde)
        K2 = 2 * tr.K
        self.zero_D = torch.zeros(K2, tr.nD, dtype=torch.long)
        self.zero_P = torch.zeros(K2, tr.nP, dtype=torch.long)
        self.zero_B = torch.zeros(K2, tr.nB, dtype=torch.long)  # the Q column: index 0
        self.pde_points = self.pde_controls = None


def _box_normals(b: torch.Tensor, C: int, *shape: int) -> torch.Tensor:
    nz = b.reshape(C, 2, -1)
    return normals(nz[:, 0], nz[:, 1]).reshape(C, *shape)


def _chunk_inputs(tr: TD3Trainer, b: torch.Tensor) -> dict[str, torch.Tensor]:
    """One member's per-step inputs from its chunk of uniforms ``b [C, row]``."""
    sl, C, m = tr.slices, b.shape[0], tr.control_dim
    out = common_chunk_inputs(tr, b)
    a_B = tr.lo + (tr.hi - tr.lo) * b[:, sl["boundary_action"]].reshape(C, tr.nB, m)
    out.update({
        "a_rand": tr.lo + (tr.hi - tr.lo) * b[:, sl["random_action"]],
        "explore_xi": _box_normals(b[:, sl["explore_noise"]], C, m),
        "s_B": torch.cat((out["s_B"], a_B), -1),
        "target_xi": _box_normals(b[:, sl["target_noise"]], C, tr.nD, m),
    })
    if tr.with_bellman:  # the Bellman term's points (n dt, x) and their controls: extra rows
        steps, s_bel = bellman_points(tr.system, tr.n_tau,
                                      b[:, sl["bellman"]].reshape(C, tr.nBel, -1))
        a_bel = tr.lo + (tr.hi - tr.lo) * b[:, sl["bellman_action"]].reshape(C, tr.nBel, m)
        out["bel_steps"], out["bel_x"], out["bel_a"] = steps, s_bel[..., 1:], a_bel
        out["s_B"] = torch.cat((out["s_B"], torch.cat((s_bel, a_bel), -1)), 1)
    return out
