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

from pirl_cli.learn import problem
from pirl_cli.learn.rng import ChunkTables, MemberStreams, normals
from pirl_cli.learn.settings import RunSettings

# the raw loss terms of an episode's records (pirl_cli.storage.METRIC_COLUMNS), then the total;
# "bellman" (the chain's Bellman term, issue 20) is 0 in a run without it
LOSS_TERMS = ("data", "pde", "boundary", "bellman")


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
    """K members of one algorithm: their counters and records (see the module docstring), their
    environment, and the step loop every algorithm shares (:meth:`step`).

    A subclass builds its networks, optimisers and replay memory from its typed settings, lays
    out its row of uniforms (:meth:`_lay_out_row`), and supplies what differs between the
    algorithms: :meth:`_make_step_inputs` (its per-step inputs), :meth:`choose_action`,
    :meth:`update`, :meth:`_set_lr`, :meth:`state` / :meth:`load` and :meth:`parameters`.
    """

    def __init__(self, settings: RunSettings):
        K = settings.num_members
        self.settings = settings
        self.K, self.seeds = K, list(settings.seeds)
        self.system = settings.system
        self.lam, self.mu, self.tau = settings.lam, settings.mu, settings.tau
        self.N_D = settings.data_steps  # an episode's steps: tau_D / dt
        self.dtype = settings.dtype
        self.lr, self.lr_final = settings.lr, settings.lr_final
        self.lr_decay_episodes = settings.lr_decay_episodes
        self.eta = settings.eta
        self.nD, self.nP, self.nB = settings.batch_data, settings.batch_pde, \
            settings.batch_boundary
        self.with_pde = self.lam > 0
        self.learning_starts = settings.learning_starts
        self.boundary_eps, self.boundary_lateral = settings.boundary_eps, \
            settings.boundary_lateral
        self.eps_min, self.eps_decay = settings.eps_min, settings.eps_decay
        # counters and records
        self.episodes_done = torch.zeros(K, dtype=torch.long)
        self.updates = torch.zeros(K, dtype=torch.long)
        self.steps = torch.zeros(K, dtype=torch.long)  # environment steps taken per member
        self.ep_return = torch.zeros(K, dtype=torch.float64)
        self.ep_length = torch.zeros(K, dtype=torch.long)
        self.ep_loss = torch.zeros(K, len(LOSS_TERMS) + 1, dtype=torch.float64)
        self.ep_updates = torch.zeros(K, dtype=torch.long)
        self.records: list[list[tuple]] = [[] for _ in range(K)]
        self.ended: list[int] = []  # members whose episode ended in the last step
        # the environment: steps to go, state, whether the next step starts an episode
        self.steps_left = torch.zeros(K, dtype=torch.long)
        self.x = torch.zeros(K, self.system.state_dim, dtype=self.dtype)
        self.need_reset = torch.ones(K, dtype=torch.bool)
        self.epsilon = torch.full((K,), settings.eps_start, dtype=torch.float64)
        self._inputs: StepInputs | None = None  # built on the first step (after a load)

    def member_generators(self) -> list[torch.Generator]:
        """One generator per member seeded with its seed: the networks' initialisation draws,
        then its stream of uniforms."""
        return [torch.Generator().manual_seed(s) for s in self.seeds]

    def _lay_out_row(self, sizes: dict[str, int], generators: list[torch.Generator]) -> None:
        """Each step's row of uniforms: the named blocks of ``sizes`` back to back, in order
        (``self.slices``), drawn from each member's stream (``self.streams``)."""
        self.slices: dict[str, slice] = {}
        off = 0
        for key, size in sizes.items():
            self.slices[key] = slice(off, off + size)
            off += size
        self.streams = MemberStreams(generators, row=off, dtype=self.dtype)

    # --- what each algorithm supplies ----------------------------------------------------
    def _make_step_inputs(self) -> StepInputs:
        """The algorithm's :class:`StepInputs` (built once, on the first step)."""
        raise NotImplementedError

    def choose_action(self, inputs: StepInputs, row) -> tuple[torch.Tensor, torch.Tensor,
                                                               torch.Tensor]:
        """Step 3 and 4: ``(s, stored action, control)`` of every member at its state ``s =
        [h, x]`` (the action as the replay memory keeps it; the control the system gets)."""
        raise NotImplementedError

    def update(self, inputs: StepInputs, row, upd: torch.Tensor, everyone: bool) -> None:
        """Steps 6 and on: one update of the members ``upd [K]`` (all of them: ``everyone``)."""
        raise NotImplementedError

    # --- the step loop --------------------------------------------------------------------
    def _step_inputs(self) -> StepInputs:
        """The per-step inputs, rebuilt for the members whose chunk of uniforms is new (a
        refill or a resume)."""
        inputs = self._inputs
        if inputs is None:
            inputs = self._inputs = self._make_step_inputs()
            inputs.refresh(self.streams, everyone=True)
        else:
            inputs.refresh(self.streams)
        return inputs

    def step(self, episodes: int) -> None:
        """One global step of every member that still has episodes to do (the others are
        frozen: no environment step, replay write, update or draw)."""
        system = self.system
        active = self.active(episodes)
        everyone = bool(active.all())
        # 1. each stepping member's stream to its next row of uniforms
        self.streams.advance(None if everyone else active.tolist())
        inputs = self._step_inputs()
        row = inputs.row(self.streams.pos)  # each member's current row of its chunk
        # 2. reset the members whose episode ended (a frozen member waits for a resume); an
        # absorbing start has its value: its one transition is terminal with that reward
        reset = self.need_reset if everyone else self.need_reset & active
        start = None
        if inputs.any_true(reset):
            self.x = torch.where(reset.unsqueeze(-1), inputs.at(inputs.x0, row), self.x)
            self.steps_left = torch.where(reset, self.N_D, self.steps_left)
            start = (reset & inputs.at(inputs.x0_absorbed, row), inputs.at(inputs.x0_value, row))
            self.need_reset = torch.zeros_like(self.need_reset) if everyone else \
                self.need_reset & ~reset
        # 3.-4. the algorithm's action, one Euler--Maruyama step, reward, termination
        s, action, control = self.choose_action(inputs, row)
        success, steps_next, x_next, done = problem.transition(
            system, self.steps_left, self.x, control, inputs.at(inputs.xi, row), start=start)
        reward = success.to(self.dtype)  # the sparse reward: 1 on a successful end
        if self.settings.shaped_reward:
            reward = problem.shaped_reward(reward, self.x, done, self.settings.shaping_c,
                                           system)
        if not everyone:  # frozen members do not move
            reward = reward * active
            done = done & active
            steps_next = torch.where(active, steps_next, self.steps_left)
            x_next = torch.where(active.unsqueeze(-1), x_next, self.x)
        s_next = problem.to_input(steps_next, x_next, system.dt)
        # 5. store the transition
        self.replay.add(s, action, reward, s_next, done, mask=None if everyone else active)
        # 6.- the update of the members still training with learning_starts transitions
        if inputs.replay_ready(self):
            upd, all_upd = active, everyone
        else:
            upd = active & (self.replay.size >= self.learning_starts)
            all_upd = bool(upd.all())
        if all_upd or bool(upd.any()):
            self.update(inputs, row, upd, all_upd)
        # bookkeeping: epsilon, counters, the episodes that ended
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
        inputs.known_any = (self.need_reset, any_done) if everyone else (None, False)
        self.steps_left, self.x = steps_next, x_next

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
        loss_bellman, loss_total, updates)`` (:data:`pirl_cli.storage.METRIC_COLUMNS`); the
        losses are the means over the episode's updates of the raw terms and of the weighted
        total (NaN without updates).
        """
        ks = torch.nonzero(ended).flatten().tolist()
        for k in ks:
            nu = int(self.ep_updates[k])
            losses = (self.ep_loss[k] / nu).tolist() if nu else \
                [math.nan] * (len(LOSS_TERMS) + 1)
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

    def add_losses(self, terms: torch.Tensor, bellman: torch.Tensor | None,
                   upd: torch.Tensor | None) -> None:
        """Add one update's terms to the episode's partial sums ``ep_loss [K, 5]``: ``terms [K,
        4]`` (data, pde, boundary, weighted total: :func:`pirl_cli.learn.losses.
        fused_terms_and_grad`) and the raw Bellman term ``bellman [K]`` (None: 0), for the
        members ``upd`` (None: all). Column by column, so that each sum is the one it was
        before the Bellman column existed."""
        el = self.ep_loss
        if upd is None:
            el[:, :3] += terms[:, :3]
            el[:, 4] += terms[:, 3]
            if bellman is not None:
                el[:, 3] += bellman
            return
        w = upd.to(torch.float64)
        t = terms.double() * w.unsqueeze(-1)
        el[:, :3] += t[:, :3]
        el[:, 4] += t[:, 3]
        if bellman is not None:
            el[:, 3] += bellman.double() * w

    def load_counters(self, c: dict) -> None:
        for key, cur in self.counters().items():
            val = torch.as_tensor(np.asarray(c[key])).to(cur.dtype)
            if key == "ep_loss" and val.ndim == 2 and val.shape[1] == cur.shape[1] - 1:
                # a checkpoint from before the Bellman column: its partial sum is not known
                # (0: the episode in progress reports the Bellman term of its updates since)
                val = torch.cat((val[:, :3], torch.zeros_like(val[:, :1]), val[:, 3:]), dim=1)
            if val.shape != cur.shape:
                raise ValueError(f"counters.{key} has shape {tuple(val.shape)}, expected "
                                 f"{tuple(cur.shape)}")
            setattr(self, key, val.clone())
        self._set_lr()

    def env_state(self) -> dict:
        """The environment part of a checkpoint: ``env`` and ``counters``."""
        return {
            "env": {"n": self.steps_left.clone(), "x": self.x.clone(),
                    "need_reset": self.need_reset.clone()},
            "counters": {"epsilon": self.epsilon.clone(),
                         **{k: v.clone() for k, v in self.counters().items()}},
        }

    def load_env_state(self, st: dict) -> None:
        """The inverse of :meth:`env_state` (a ValueError naming a wrongly shaped array)."""
        env, c = st["env"], st["counters"]
        K, n = self.K, self.system.state_dim
        self.steps_left = _loaded(env["n"], torch.long, (K,), "env.n")
        self.x = _loaded(env["x"], self.dtype, (K, n), "env.x")
        self.need_reset = _loaded(env["need_reset"], torch.bool, (K,), "env.need_reset")
        self.epsilon = _loaded(c["epsilon"], torch.float64, (K,), "counters.epsilon")
        self.load_counters(c)

    def state(self) -> dict:
        """The whole training state as a tree with the member axis first (subclasses)."""
        raise NotImplementedError

    def member_state(self, k: int) -> tuple[dict, list[tuple]]:
        """Member ``k``'s state tree (member axis of length 1) and its records, copied."""
        return member_slice(self.state(), k), list(self.records[k])



def _loaded(value, dtype: torch.dtype, shape: tuple, name: str) -> torch.Tensor:
    t = torch.as_tensor(np.asarray(value)).to(dtype)
    if tuple(t.shape) != shape:
        raise ValueError(f"{name} has shape {tuple(t.shape)}, expected {shape}")
    return t.clone()


class StepInputs(ChunkTables):
    """What the step loop keeps between steps: each member's chunk of uniforms turned into
    per-step inputs (:class:`pirl_cli.learn.rng.ChunkTables`; the tables every algorithm has are
    those of :func:`common_chunk_inputs`), the view of the replay uniforms, and two caches of
    the lock-step path. Algorithms add their workspace and views (subclasses)."""

    def __init__(self, run: EnsembleRun, build):
        super().__init__(run.K, build)
        self.replay_slice = run.slices["replay"]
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

    def replay_ready(self, run: EnsembleRun) -> bool:
        """Whether every member has ``learning_starts`` transitions (then for good: the
        replay sizes never shrink, unless a resume replaces them)."""
        size = run.replay.size
        if size is self._ready_src:
            return True
        if bool((size >= run.learning_starts).all()):
            self._ready_src = size
            return True
        return False


def common_chunk_inputs(run: EnsembleRun, b: torch.Tensor) -> dict[str, torch.Tensor]:
    """The per-step inputs every algorithm draws, from one member's chunk ``b [C, row]``: the
    reset state ``x0 ~ U(Omega_D)``, whether it is absorbing and its value, the exploration
    uniform, the noise increment ``xi``, the boundary points ``s_B`` with their targets and
    (``lam > 0``) the collocation points ``s_P``."""
    system, sl, C = run.system, run.slices, b.shape[0]
    x0 = system.omega_D.from_unit(b[:, sl["reset"]])
    noise = b[:, sl["noise"]].reshape(C, 2, -1)
    s_B, target_B = problem.boundary_points(
        system, run.tau, b[:, sl["boundary"]].reshape(C, run.nB, -1), run.boundary_eps,
        run.boundary_lateral)
    absorbed, value = problem.start_status(system, x0)
    out = {
        "x0": x0,
        "x0_absorbed": absorbed,
        "x0_value": value,
        "explore_u": b[:, sl["explore"]].squeeze(-1).double(),
        "xi": normals(noise[:, 0], noise[:, 1]),
        "s_B": s_B,
        "target_B": target_B,
    }
    if run.with_pde:
        out["s_P"] = problem.pde_points(system, run.tau, b[:, sl["pde"]].reshape(C, run.nP, -1))
    return out
