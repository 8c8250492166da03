"""``pirl evaluate``: a checkpoint's critic and policy against Monte Carlo and the exact DP
(docs/design.md §4-5), on the system's evaluation sets (:mod:`pirl_cli.systems.evalsets`).

Two sets, named in the system's YAML (``evaluation.critic`` and ``evaluation.policy``; on beard
the paper's 10x10 and 100x100 grids, ``eval10`` and ``paper100``), or given as settings
``critic_set=NAME policy_set=NAME``. For every member:

- on the critic set: the critic's estimate ``max_a Q([tau, x], a)`` and the greedy-action map;
  the Monte Carlo probability of the critic's greedy policy (``paths`` per start); the exact
  ``Psi*`` (DP, cached) when the system allows it; ``mse_critic_vs_mc`` (the paper's Fig. 4a
  metric), ``mse_critic_vs_exact`` and ``mse_policy_mc_vs_exact``, each with the standard error
  of the MC noise in it (delta method: ``SE^2 = sum_i (2 d_i se_i)^2 / n^2``) and the noise floor
  ``mean(se_i^2)`` that an MSE against MC can never go below. The two critic MSEs are over the
  set's states in C minus T (issue 20 item 5: outside C the value is 0, in T it is 1, and the
  critic is trained on neither); ``mse_critic_vs_mc_all_states`` and
  ``mse_critic_vs_exact_all_states`` are the same over every state of the set;
- on the policy set: the policy's mean probability next to ``Psi*``'s, and their difference
  ``optimality_gap_<set>`` (exact minus policy; positive up to MC noise). These keys carry the
  set's name: ``policy_mc_mean_paper100``, ``exact_mean_paper100``, ... on beard.

Every member's Monte Carlo paths come from streams derived from (evaluation seed, the member's
training seed, the set's name), so member ``k`` of an ensemble gets exactly the numbers of its
standalone run. For ``K > 1`` the *ensemble* is assessed the same way: its critic is the mean
over members of their estimates ``max_a Q_k``, with the spread (standard deviation, ddof = 1,
and min/max per state) as an uncertainty band; its policy is greedy with respect to the
members' mean ``Q``; with the exact solution, a calibration of the bands on the policy set
(:func:`pirl_cli.jobs.evaluation_scores.calibration`, ``calibration.png``).

``--json`` writes every grid as ``{"axes": [[...], ...], "values": nested}`` (axis order,
:meth:`EvalSet.to_json`), a sample set as ``{"points": [...], "values": [...]}``. Results go to
``evaluation.h5`` beside the checkpoint (atomically; its root attribute ``checkpoint_sha256``
names the checkpoint's bytes) and to a rich table or one JSON document.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from omegaconf import OmegaConf

from pirl_cli.config import ConfigError, whole_steps
from pirl_cli.jobs.critic import Critic
from pirl_cli.jobs.ensemble_rules import ENSEMBLE_RANK, rank_setting, td3_policy_setting

# the printed table and the calibration figure live beside (re-exported: cli imports them here)
from pirl_cli.jobs.evaluation_report import plot_calibration, print_evaluation  # noqa: F401
from pirl_cli.jobs.evaluation_scores import calibration, mse_with_se
from pirl_cli.jobs.montecarlo import exact_solution, exact_values
from pirl_cli.jobs.rundir import file_sha256
from pirl_cli.learn.rng import derived_generator
from pirl_cli.storage import atomic_h5, stamp
from pirl_cli.systems.evalsets import EvalSet, mean_se
from pirl_cli.truth.montecarlo import NOISE, safety_probabilities, safety_probability
from pirl_cli.truth.regret import regret_decomposition

EVAL_FORMAT = "pirl-evaluation"
# the exact reference of a TD3 checkpoint (control_levels=null): the DP over this many values per
# control input over the control box, its continuous-control optimum up to that grid
TD3_CONTROL_LEVELS = 11
GRID_KEYS = ("critic_grid", "greedy_action_grid", "policy_mc_grid", "policy_mc_se_grid",
             "exact_grid")
ENSEMBLE_GRID_KEYS = ("critic_std_grid", "critic_min_grid", "critic_max_grid",
                      "critic_max_mean_q_grid")
CRITIC_KEYS = ("critic_mean", "policy_mc_mean", "exact_mean", "mse_critic_vs_mc",
               "mse_critic_vs_mc_se", "mse_critic_vs_exact", "mse_policy_mc_vs_exact",
               "mse_policy_mc_vs_exact_se", "mse_critic_vs_mc_all_states",
               "mse_critic_vs_mc_all_states_se", "mse_critic_vs_exact_all_states",
               "regret_sum", "regret_sum_se")
# the headline critic MSEs (``mse_critic_vs_mc``, ``mse_critic_vs_exact``) are over the critic
# set's states in C minus T, where the value is defined by the critic (issue 20 item 5): outside C
# the value is 0 and inside T (reach-avoid) it is 1 by definition, and the critic is trained on
# neither. Their ``_all_states`` twins are over every state of the set.
SCORED_STATES = "C minus T"
N_CRITIC_KEYS = 11  # CRITIC_KEYS before the regret's


def summary_keys(policy_set: str) -> tuple[str, ...]:
    """The scalar keys of a member's result (one value per member in ``evaluation.h5``)."""
    return (*CRITIC_KEYS[:N_CRITIC_KEYS], f"policy_mc_mean_{policy_set}",
            f"policy_mc_mean_{policy_set}_se", f"exact_mean_{policy_set}",
            f"optimality_gap_{policy_set}", f"advantage_over_baseline_{policy_set}",
            *CRITIC_KEYS[N_CRITIC_KEYS:])


class _Context:
    """What every estimator of one checkpoint is assessed against."""

    def __init__(self, system, n_steps: int, cs: EvalSet, ps: EvalSet, sol, paths: int,
                 paths_policy: int, integrator: str, mc: bool, regret_paths: int, bar=None,
                 forward: str = "fast", exact: dict | None = None, noise: str = NOISE):
        self.system, self.n_steps, self.cs, self.ps, self.sol = system, n_steps, cs, ps, sol
        self.forward = forward  # the simulated policies' network forward (FORWARDS)
        self.noise = noise  # the dtype the Monte Carlo's noise is drawn in (NOISE_DTYPES)
        self.bar, self.done = bar, 0  # the Monte Carlo's progress: paths simulated so far
        self.paths, self.paths_policy, self.integrator = paths, paths_policy, integrator
        self.mc, self.regret_paths = mc, regret_paths
        # the critic set's states in C minus T: where the headline critic MSEs are taken
        self.scored = (system.is_safe(cs.starts) & ~system.in_target(cs.starts)).numpy()
        # Psi* on the two sets (``exact``: {set name: values}, None without an exact solution)
        self.exact_c = None if exact is None else exact[cs.name]
        self.exact_p = None if exact is None else exact[ps.name]


def _mc(ctx: _Context, policy, es: EvalSet, paths: int, generators: list, what: str,
        members: bool = False) -> list[tuple[np.ndarray, np.ndarray]]:
    """Monte Carlo of one policy (or, ``members``, of every member's at once: one batched
    network forward per block, :func:`pirl_cli.truth.montecarlo.safety_probabilities`) on
    ``es`` with one generator per policy; reports the paths to the evaluation's progress."""
    base = ctx.done

    def tick(done: int, _total: int) -> None:
        if ctx.bar is not None:
            ctx.bar.update(base + done, f"Monte Carlo: {what} on {es.name}")

    if members:
        out = safety_probabilities(ctx.system, policy, es.starts, ctx.n_steps, paths,
                                   integrator=ctx.integrator, generators=generators,
                                   progress=tick, noise=ctx.noise)
    else:
        out = [safety_probability(ctx.system, policy, es.starts, ctx.n_steps, paths,
                                  integrator=ctx.integrator, generator=generators[0],
                                  progress=tick, noise=ctx.noise)]
    ctx.done = base + len(generators) * int(es.starts.shape[0]) * paths
    return out


def _members_mc(ctx: _Context, critic: Critic, seed: int) -> list[tuple]:
    """Every member's Monte Carlo on both sets in one lockstep simulation per set, with the
    streams a standalone evaluation of the member uses (``("mc", seed, "member", its seed,
    set)``): ``[(critic set (p, se), policy set (p, se)), ...]`` per member."""
    per_set = []
    for es, paths in ((ctx.cs, ctx.paths), (ctx.ps, ctx.paths_policy)):
        gens = [derived_generator("mc", seed, "member", s, es.name) for s in critic.seeds]
        per_set.append(_mc(ctx, critic.members_policy(ctx.forward), es, paths, gens,
                           f"{critic.K} members", members=True))
    return list(zip(*per_set, strict=True))


def _assess(ctx: _Context, policy, critic: np.ndarray, actions: np.ndarray, key: tuple,
            mc: tuple | None = None) -> dict:
    """The numbers of one estimator: its critic on the critic set ``[S]``, its policy's
    controls there ``[S, m]`` and the policy, against Monte Carlo of that policy and ``Psi*``.
    ``mc``: the policy's Monte Carlo on the two sets if already simulated (the members',
    :func:`_members_mc`, from the same streams), else it is simulated here.

    ``key`` names the estimator's random streams (:func:`pirl_cli.learn.rng.derived_generator`): the
    Monte Carlo on each set and the regret paths each get their own, so a member's numbers
    depend on nothing but its weights and the evaluation seed. Per-start arrays are kept flat
    (``[S]``); :func:`_to_json` turns them into the set's layout.
    """
    system, cs, ps = ctx.system, ctx.cs, ctx.ps
    # the control map: [S] for one input, [m, S] (one map per input) for several
    m = {"critic_grid": critic, "critic_mean": float(critic.mean()),
         "greedy_action_grid": actions[:, 0] if actions.shape[1] == 1 else actions.T}
    if ctx.exact_c is not None:
        m["exact_grid"] = ctx.exact_c
        m["exact_mean"] = float(ctx.exact_c.mean())
        sq = (critic - ctx.exact_c) ** 2
        m["mse_critic_vs_exact"] = float(np.mean(sq[ctx.scored])) if ctx.scored.any() \
            else float("nan")
        m["mse_critic_vs_exact_all_states"] = float(np.mean(sq))
        m[f"exact_mean_{ps.name}"] = float(ctx.exact_p.mean())
    if ctx.mc:
        if mc is None:
            what = "ensemble" if key[2] == "ensemble" else f"policy {key[2:]}"
            mc = (_mc(ctx, policy, cs, ctx.paths, [derived_generator(*key, cs.name)], what)[0],
                  _mc(ctx, policy, ps, ctx.paths_policy, [derived_generator(*key, ps.name)],
                      what)[0])
        (p, se), (pp, sep) = mc
        m["policy_mc_grid"], m["policy_mc_se_grid"] = p, se
        m["policy_mc_mean"] = float(p.mean())
        (m["mse_critic_vs_mc"], m["mse_critic_vs_mc_se"],
         m["mc_noise_floor"]) = mse_with_se(critic, p, se, ctx.scored)
        (m["mse_critic_vs_mc_all_states"], m["mse_critic_vs_mc_all_states_se"],
         _) = mse_with_se(critic, p, se)
        m[f"policy_mc_mean_{ps.name}"] = float(pp.mean())
        m[f"policy_mc_mean_{ps.name}_se"] = mean_se(sep)
        if ctx.exact_c is not None:
            (m["mse_policy_mc_vs_exact"], m["mse_policy_mc_vs_exact_se"],
             _) = mse_with_se(p, ctx.exact_c, se)
            m[f"optimality_gap_{ps.name}"] = (m[f"exact_mean_{ps.name}"]
                                              - m[f"policy_mc_mean_{ps.name}"])
    if ctx.regret_paths > 0 and ctx.sol is not None and ctx.integrator == "euler":
        per_step, _, rse = regret_decomposition(system, policy, ctx.sol, ps.starts,
                                                ctx.regret_paths,
                                                generator=derived_generator(*key, "regret"))
        m["regret_by_step"] = per_step.tolist()  # index k: N - k steps to go
        m["regret_sum"] = float(per_step.sum())
        m["regret_sum_se"] = rse
    return m


def evaluate_checkpoint(checkpoint: str | Path, tau: float | None = None, paths: int = 1000,
                        paths_policy: int = 100, seed: int = 0, integrator: str = "euler",
                        mc: bool = True, exact: bool = True, cache_dir: str | None = None,
                        regret_paths: int = 0, critic_set: str | None = None,
                        policy_set: str | None = None, paths_paper100: int | None = None,
                        control_levels: int | None = None, policy_forward: str = "fast",
                        mc_noise: str = NOISE, ensemble_rank: str = ENSEMBLE_RANK,
                        progress=None, td3_policy: str | None = None) -> dict:
    """Evaluate every member of ``checkpoint`` and, for ``K > 1``, the ensemble; write
    ``evaluation.h5`` (and ``calibration.png``) beside it; return the results.

    ``regret_paths > 0`` adds the regret decomposition of each greedy policy on the policy set
    (:mod:`pirl_cli.truth.regret`; Euler and an exact solution needed): where, in steps to go, the
    policy's gap to ``Psi*`` arises. It is taken against the DP's controls (a grid with
    ``control_levels``): a policy's control is matched to them by value, and one that is not
    among them (a TD3 actor's) is assessed by ``Q*`` at that control.
    ``paths_paper100`` is the old name of ``paths_policy``.

    The exact reference ``Psi*`` is the DP over the system's actions, or over a grid of
    ``control_levels`` values per input over its control box (``pirl solve control_levels=L``);
    ``None``: the system's actions for a DQN checkpoint, :data:`TD3_CONTROL_LEVELS` for a TD3
    one (whose actor chooses from the whole box, so the finite set's optimum is not its bound).
    Set it on a DQN checkpoint to measure its loss to the continuous optimum.

    ``policy_forward`` (:data:`pirl_cli.jobs.critic.FORWARDS`): the network forward of the
    policies the Monte Carlo simulates, ``fast`` (tanh as ``2 sigmoid(2 z) - 1``, 5-10x faster
    on the CPU measured, within 1.8e-7 of it) or ``exact`` (the training forward bit for bit);
    the critic's reported values and greedy maps always use the exact one.
    ``mc_noise`` (:data:`pirl_cli.truth.montecarlo.NOISE_DTYPES`): the dtype the Monte Carlo
    draws its noise in, float32 (the default: 5.7x cheaper draws, far below any standard error,
    :data:`pirl_cli.truth.montecarlo.NOISE`) or float64 (the streams of pirl before it).
    ``ensemble_rank`` (:data:`pirl_cli.jobs.ensemble_rules.ENSEMBLE_RANKS`, TD3 ensembles only): the
    ensemble's control is per input the median of its members' controls (``median``, the
    default: no critic forward), the member control with the best mean ``Q_1`` (``q1``, K^2
    critic forwards per state and step), the best mean value (``value``, twice those) or the
    most central member control (``medoid``). ``td3_policy`` (TD3 only; None: the checkpoint's
    ``algorithm.policy``): each member's control, its actor's (``actor``) or the best of it and
    the grid of the box for its critic (``greedy``, :mod:`pirl_cli.jobs.ensemble_rules`); the
    ensemble's rule then picks among those controls, and every member's value estimate is its
    critic's at them.

    The members' Monte Carlo runs as one lockstep simulation of the K members per set (one
    batched network forward per block of a step, issue 22 item 3), each member on its own
    streams, so member ``k``'s numbers are those of its standalone evaluation.
    ``progress`` (true | false | null: on a terminal) shows the phases (exact solution, Monte
    Carlo paths with count and ETA) on stderr (:mod:`pirl_cli.progress`).
    """
    if paths_paper100 is not None:
        paths_policy = paths_paper100
    critic = Critic.load(checkpoint)
    system = critic.system
    if critic.family == "td3":
        critic.ensemble_rank = rank_setting(ensemble_rank)
        critic.td3_policy = td3_policy_setting(td3_policy, critic.td3_policy)
    tau = float(critic.cfg.tau) if tau is None else float(tau)
    if not tau > 0:
        raise ConfigError(f"tau={tau!r} is invalid: the outlook horizon must be > 0")
    n_steps = whole_steps(tau, system.dt, "tau")
    names = system.eval_names()
    try:
        cs = system.eval_set(critic_set or names[0])
        ps = system.eval_set(policy_set or names[1])
    except ValueError as exc:
        raise ConfigError(str(exc)) from None
    sol, exact_v = None, None
    if control_levels is None and critic.family == "td3":
        control_levels = TD3_CONTROL_LEVELS
    if exact and system.state_dim <= 3:
        _note(progress, f"evaluate: exact solution of {system.name} ({n_steps} steps; cached "
                        f"after its first solve)")
        try:
            if regret_paths > 0:  # the regret needs the whole solution (its Q tables)
                sol = exact_solution(system, n_steps, integrator, cache_dir,
                                     control_levels=control_levels)
                exact_v = {es.name: sol.value(n_steps, es.starts).double().numpy()
                           for es in (cs, ps)}
            else:  # the values on the two sets, from the value cache where it has them
                exact_v, sol = exact_values(system, n_steps, {cs.name: cs.starts,
                                                              ps.name: ps.starts},
                                            integrator, cache_dir, control_levels)
        except (ValueError, NotImplementedError) as exc:  # e.g. a safe set DP cannot grid
            exact_note = f"no exact solution: {exc}"
        else:
            exact_note = "dp" if control_levels is None else \
                f"dp over {control_levels} control levels per input"
    else:
        exact_note = "not requested" if not exact else "state dimension > 3"
    from pirl_cli.progress import Progress

    estimators = critic.K + (critic.K > 1)
    total = (estimators * (cs.starts.shape[0] * paths + ps.starts.shape[0] * paths_policy)
             + (ps.starts.shape[0] * paths_policy if system.has_nominal else 0)) if mc else 0
    with Progress("evaluate", total, setting=progress, unit="paths") as bar:
        ctx = _Context(system, n_steps, cs, ps, sol, paths, paths_policy, integrator, mc,
                       regret_paths, bar, policy_forward, exact_v, mc_noise)
        with torch.no_grad():
            value = critic.value(tau, cs.starts).double().numpy()  # [K, S]
            actions = critic.actions(tau, cs.starts).double().numpy()  # [K, S, m]
        mcs = _members_mc(ctx, critic, seed) if mc else [None] * critic.K
        members = []
        for k in range(critic.K):
            m = {"member": k, "seed": critic.seeds[k], "episodes": int(critic.episodes[k])}
            m.update(_assess(ctx, critic.policy(k, ctx.forward), value[k], actions[k],
                             ("mc", seed, "member", critic.seeds[k]), mcs[k]))
            members.append(m)
        ensemble = _ensemble(critic, ctx, tau, value, seed, members) if critic.K > 1 else None
        baseline = _baseline(ctx, seed, [*members, *([ensemble] if ensemble else [])])
    result = {
        "checkpoint": str(checkpoint),
        "system": system.name,
        "problem": system.problem,
        "tau": tau,
        "n_steps": n_steps,
        "integrator": integrator,
        "paths": paths if mc else 0,
        "paths_policy": paths_policy if mc else 0,
        "critic_set": cs.describe(),
        "policy_set": ps.describe(),
        "exact": exact_note,
        "control_levels": control_levels,
        "seed": seed,
        "policy_forward": policy_forward,
        "mc_noise": mc_noise,
        "ensemble_rank": critic.ensemble_rank if critic.family == "td3" else "",
        "td3_policy": critic.td3_policy if critic.family == "td3" else "",
        "checkpoint_sha256": file_sha256(checkpoint),
        "critic_mse_states": SCORED_STATES,
        "critic_set_states": int(cs.starts.shape[0]),
        "critic_set_scored_states": int(ctx.scored.sum()),
    }
    if baseline is not None:
        result["baseline"] = baseline
    out = Path(checkpoint).with_name("evaluation.h5")
    _write_evaluation(out, critic, result, members, ensemble, cs, ps)
    members = [_to_json(m, cs) for m in members]
    if critic.K == 1:
        result.update(members[0])
    else:
        result["members"] = members
        result["ensemble"] = _to_json(ensemble, cs)
    result["evaluation_file"] = str(out)
    if ensemble is not None and "calibration" in ensemble:
        result["figures"] = [str(plot_calibration(Path(checkpoint).with_name("calibration.png"),
                                                  ensemble["calibration"], critic.K))]
    return result


def _note(progress, text: str) -> None:
    """A phase's one line on stderr where progress is shown (:func:`pirl_cli.progress.wanted`)."""
    import sys

    from pirl_cli.progress import wanted

    if wanted(progress):
        print(text, file=sys.stderr, flush=True)


def _baseline(ctx: _Context, seed: int, estimators: list[dict]) -> dict | None:
    """Monte Carlo of the system's baseline controller (``nominal``) on the policy set, and each
    estimator's advantage over it (the target where no exact solution exists: cart-pole)."""
    if not ctx.mc or not ctx.system.has_nominal:
        return None
    from pirl_cli.truth.montecarlo import nominal_policy

    ps = ctx.ps
    (p, se), = _mc(ctx, nominal_policy(ctx.system), ps, ctx.paths_policy,
                   [derived_generator("mc", seed, "nominal", ps.name)], "baseline")
    b = {"controller": "nominal", f"policy_mc_mean_{ps.name}": float(p.mean()),
         f"policy_mc_mean_{ps.name}_se": mean_se(se)}
    for m in estimators:
        m[f"advantage_over_baseline_{ps.name}"] = (m[f"policy_mc_mean_{ps.name}"]
                                                   - b[f"policy_mc_mean_{ps.name}"])
    return b


def _to_json(m: dict, cs: EvalSet) -> dict:
    """A result with its per-start arrays in the critic set's layout."""
    return {k: cs.to_json(v) if k in GRID_KEYS or k in ENSEMBLE_GRID_KEYS else v
            for k, v in m.items()}


def _ensemble(critic, ctx: _Context, tau, value, seed, members) -> dict:
    """The ensemble as one estimator: the members' mean critic with its spread, and the greedy
    policy of the members' mean Q, assessed exactly like a member (:func:`_assess`)."""
    starts = ctx.cs.starts
    with torch.no_grad():
        acts = critic.ensemble_actions(tau, starts).double().numpy()
        q_mean = critic.ensemble_q_value(tau, starts).double().numpy()
    e = {"members": critic.K, "seeds": list(critic.seeds)}
    e.update(_assess(ctx, critic.policy("ensemble", ctx.forward), value.mean(0), acts,
                     ("mc", seed, "ensemble", *critic.seeds)))
    e["critic_std_grid"] = value.std(0, ddof=1)
    e["critic_min_grid"] = value.min(0)
    e["critic_max_grid"] = value.max(0)
    e["critic_max_mean_q_grid"] = q_mean
    if ctx.exact_c is not None:
        e["band_coverage"] = float(np.mean((ctx.exact_c >= value.min(0))
                                           & (ctx.exact_c <= value.max(0))))
        with torch.no_grad():
            vp = critic.value(tau, ctx.ps.starts).double().numpy()
        e["calibration"] = calibration(vp, ctx.exact_p)
    # the average member, next to the ensemble (the "better than a typical member" claim)
    e["member_average"] = {k: float(np.mean([m[k] for m in members]))
                           for k in summary_keys(ctx.ps.name) if k in members[0]}
    return e


def _write_evaluation(out: Path, critic, result: dict, members: list[dict],
                      ensemble: dict | None, cs: EvalSet, ps: EvalSet) -> None:
    """``evaluation.h5``: per-member arrays ``[K, *set shape]`` (axis order), one value per
    member of every summary key (read by ``pirl compare``), the ensemble's, and the sets."""
    with atomic_h5(out) as f:
        stamp(f, EVAL_FORMAT, OmegaConf.to_yaml(critic.cfg))
        for key in ("checkpoint", "tau", "integrator", "paths", "paths_policy", "exact",
                    "seed", "policy_forward", "mc_noise", "ensemble_rank", "td3_policy", "problem",
                    "checkpoint_sha256",
                    "critic_mse_states", "critic_set_states", "critic_set_scored_states"):
            f.attrs[key] = result[key]
        f.attrs["control_levels"] = -1 if result["control_levels"] is None else \
            int(result["control_levels"])  # -1: the system's actions
        f.attrs["critic_set"], f.attrs["policy_set"] = cs.name, ps.name
        for s in (cs, ps):
            g = f.require_group(f"sets/{s.name}")
            g.create_dataset("starts", data=s.starts.numpy(), track_times=False)
            for i, a in enumerate(s.axes):
                g.create_dataset(f"axis{i}", data=a, track_times=False)
            g.attrs["dims"] = np.asarray(s.dims, dtype=np.int64)
        f.create_dataset("seeds", data=np.asarray(critic.seeds), track_times=False)
        for key in GRID_KEYS:
            if key in members[0]:
                f.create_dataset(key, data=np.stack([cs.reshape(m[key]) for m in members]),
                                 track_times=False)
        if "regret_by_step" in members[0]:
            f.create_dataset("regret_by_step", data=np.asarray(
                [m["regret_by_step"] for m in members]), track_times=False)
        g = f.create_group("summary")  # one value per member, read by `pirl compare`
        for key in summary_keys(ps.name):
            if key in members[0]:
                g.create_dataset(key, data=np.asarray([m[key] for m in members], dtype=float),
                                 track_times=False)
        if ensemble is not None:
            ge = f.create_group("ensemble")
            for key in (*GRID_KEYS, *ENSEMBLE_GRID_KEYS):
                if key in ensemble:
                    ge.create_dataset(key, data=cs.reshape(ensemble[key]), track_times=False)
            gs = ge.create_group("summary")
            for key in (*summary_keys(ps.name), "band_coverage"):
                if key in ensemble:
                    gs.create_dataset(key, data=float(ensemble[key]), track_times=False)
            if "calibration" in ensemble:
                c = ensemble["calibration"]
                gc = ge.create_group("calibration")
                for key in ("levels", "coverage"):
                    gc.create_dataset(key, data=np.asarray(c[key]), track_times=False)
                for key in ("band_coverage", "band_nominal", "points"):
                    gc.attrs[key] = c[key]
