"""The confirmation stage of the near-boundary check (issue 19, item 5;
docs/systems/GROUND_TRUTH.md).

``pirl solve convergence=true`` checks on the states of :func:`~.convergence.boundary_sets`
that the DP is not below the Monte Carlo of its own greedy policy (the optimum is no less than
any policy's value). Each set's verdict is a one-sided test at the family-wise level 5 % over
its states (plus a test of its mean), so an exact DP still fails some set of some system by
chance (over the ~11 sets of the shipped systems in about 40 % of full runs), and with fixed
seeds the same false alarm repeats on every run (planar's walls at the check's seed 1000).

:func:`confirm_boundary_check` replicates the test where it failed: every state of a failed set
is simulated again with ``factor`` times the paths from a stream of its own, independent of
the first, and the set's verdict is the same rule applied to the fresh estimates alone. An
exact DP then fails a set with probability at most ``0.05 * 0.05`` (both samples must fail); a
DP below its policy by ``b`` fails the replicate with more power than the first stage (its
standard error is ``sqrt(factor)`` times smaller), so a real deficit is still reported.
"""

from __future__ import annotations

import numpy as np
import torch

CONFIRM_FACTOR = 5  # the replicate's paths per state, in multiples of the first stage's
CONFIRM_SEED = 7919  # the replicate's stream of set k: seed + CONFIRM_SEED * (k + 1)


def set_verdict(v: np.ndarray, p: np.ndarray, paths: int, z: float) -> dict:
    """The rule of the first stage on estimates ``p`` (``paths`` per state) against the DP's
    ``v``: every state ``V >= MC - z SE`` and the mean of ``V - MC`` above ``-2 SE`` of that
    mean, ``SE = sqrt((p (1 - p) + 1 / M) / M)`` (never 0)."""
    se = np.sqrt((p * (1.0 - p) + 1.0 / paths) / paths)
    diff = v - p
    pooled = float(diff.mean() + 2.0 * np.sqrt((se**2).sum()) / len(v))
    worst = int(np.argmin(diff + z * se))
    return {"mc": p.tolist(), "se": se.tolist(), "mean_mc_minus_V": float(-diff.mean()),
            "worst_family_margin": float((diff + z * se)[worst]), "worst_index": worst,
            "mean_margin": pooled, "passed": bool((diff + z * se >= 0).all() and pooled >= 0)}


def confirm_boundary_check(system, sol, n_steps: int, check: dict, integrator: str,
                           seed: int = 0, factor: int = CONFIRM_FACTOR) -> dict:
    """``check`` (the first stage: ``pirl_cli.jobs.solve.boundary_check``) with every failed
    set replicated on fresh paths: per such set ``confirmation`` (``paths``, ``seed`` and the
    fresh estimates with :func:`set_verdict`) and ``passed`` the replicate's verdict
    (``first_stage_passed`` keeps the first); the overall ``passed`` is recomputed. Sets that
    passed are left as they are."""
    from pirl_cli.truth import montecarlo

    paths = int(check["paths"]) * int(factor)
    pol = sol.policy()
    for k, s in enumerate(check["sets"].values()):
        if s["passed"] or "confirmation" in s:
            continue
        x = torch.tensor(s["states"], dtype=torch.float64)
        v = np.asarray(s["V"], dtype=np.float64)
        stream = int(seed) + CONFIRM_SEED * (k + 1)
        p, _ = montecarlo.safety_probability(
            system, pol, x, n_steps, paths, integrator=integrator,
            generator=torch.Generator().manual_seed(stream), dtype=torch.float64)
        again = set_verdict(v, np.asarray(p, dtype=np.float64), paths, float(s["z_family"]))
        s["confirmation"] = {"paths": paths, "seed": stream, **again}
        s["first_stage_passed"] = False
        s["passed"] = again["passed"]
    check["passed"] = all(s["passed"] for s in check["sets"].values())
    return check
