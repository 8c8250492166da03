"""Vectorised Monte Carlo estimate of a policy's safety probability (DESIGN sections 1, 4, 6a).

A path started at ``X_0 = x`` is *safe* iff ``X_0, X_1, ..., X_N`` all lie in the (open) safe
set ``C``: that is ``N + 1`` checks, ``X_0`` and ``X_N`` included, with ``N = n_steps``. The
estimate over ``M`` paths is the fraction of safe paths, reported with its standard error
``sqrt(p (1 - p) / M)``.

A *policy* is a callable ``policy(n_remaining, x) -> u``: ``n_remaining`` is a ``LongTensor
[B]`` holding the number of steps still to go from the state ``x [B, n]`` (``N - k`` at
``X_k``), and ``u [B, m]`` are the controls. The remaining-time argument is what a time-varying
policy needs, e.g. the greedy policy of a learned ``Q([h, x], a)`` with ``h = n * dt`` or of the
DP solution (:mod:`pirl_cli.truth.dp`).

The start states usually come from a system's evaluation sets (:mod:`pirl_cli.systems.evalsets`).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import torch

from pirl_cli.systems.base import System

Policy = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]
"""``policy(n_remaining: LongTensor [B], x: Tensor [B, n]) -> u: Tensor [B, m]``."""

StreamsPolicy = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]
"""``policy(n_remaining: LongTensor [L], x: Tensor [J, L, n]) -> u: Tensor [J, L, m]``: J
policies at once, row block ``j`` stream ``j``'s (:func:`safety_probabilities`)."""

INTEGRATORS = ("euler", "rk4")
# rows of one block of a simulation step, over all streams (each of J streams gets CHUNK // J,
# at least MIN_CHUNK): 8192 x 32 float32 activations (1 MiB) stay in the cache. Measured (one
# thread, this 2-core machine): the 3x32 tanh network's forward and argmax on 409600 rows took
# 428 ms at once, 242 / 238 / 206 / 219 ms in blocks of 65536 / 16384 / 4096 / 1024 rows; 8
# streams of a 3x64 network in blocks of 8 x 8192 rows 1.2-1.3x the time of 8 x 1024; the whole
# evaluation: README "Evaluation speed"
CHUNK = 8192
MIN_CHUNK = 512
# the dtype the noise xi is drawn in (``noise`` of :func:`safety_probability`): float32 by
# default (issue 22 item 3: "float32 where the standard error allows it"). torch draws float32
# normals vectorised, 2.3 ns per number on the CPU measured, float64 ones at 13 ns (a tenth of a
# cart-pole evaluation). The step uses xi in the states' dtype; what float32 changes is below
# any standard error: xi's relative rounding 6e-8, and Box--Muller on float32 uniforms (steps of
# 2^-24) reaches radius sqrt(2 ln 2^24) = 5.77 at most, so a pair of draws is cut off with
# probability exp(-5.77^2 / 2) = 6e-8. ``float64`` draws the streams of pirl before it. (The
# regret decomposition, truth/regret.py, draws its own noise, in float64: not a hot path.)
NOISE_DTYPES = {"float32": torch.float32, "float64": torch.float64}
NOISE = "float32"



# --------------------------------------------------------------------------------------------
# policies
# --------------------------------------------------------------------------------------------
def nominal_policy(system: System) -> Policy:
    """The system's nominal (continuous-action) controller ``u = system.nominal(x)``."""
    if not system.has_nominal:
        raise ValueError(f"system {system.name!r} has no nominal controller")

    def policy(n_remaining: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
        return system.nominal(x)

    return policy


def constant_policy(system: System, u: float | Sequence[float]) -> Policy:
    """The constant control ``u`` (a scalar for a 1-dim control, else a ``control_dim`` list)."""
    m = system.control_dim
    uu = torch.as_tensor(u, dtype=torch.float64).reshape(-1)
    if uu.numel() != m:
        raise ValueError(f"constant_policy: u must have {m} entries, got {list(uu.tolist())}")

    def policy(n_remaining: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
        return uu.to(x).expand(x.shape[0], m)

    return policy


def random_policy(system: System, generator: torch.Generator) -> Policy:
    """Uniformly random actions from ``system.actions``, drawn independently at every call."""
    acts = system.actions

    def policy(n_remaining: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
        idx = torch.randint(acts.shape[0], (x.shape[0],), generator=generator)
        return acts.to(x)[idx]

    return policy


def greedy_policy(system: System, q_fn: Callable[[torch.Tensor, torch.Tensor], torch.Tensor]
                  ) -> Policy:
    """Greedy policy of a q-function: ``u = actions[argmax_a q_fn(n_remaining, x)[:, a]]``.

    ``q_fn(n_remaining [B], x [B, n]) -> [B, A]`` (e.g. a learned ``Q([n * dt, x], .)``); ties
    go to the lowest action index. For scripts and the tests (the DP's greedy policy in
    tests/test_dp*.py): pirl's own jobs build their policies in :mod:`pirl_cli.jobs.critic`.
    """
    acts = system.actions

    def policy(n_remaining: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
        q = q_fn(n_remaining, x)
        return acts.to(x)[q.argmax(dim=-1).to(torch.long)]

    return policy


# --------------------------------------------------------------------------------------------
# simulation
# --------------------------------------------------------------------------------------------
def _noise_increment(system: System, x: torch.Tensor, u: torch.Tensor, xi: torch.Tensor
                     ) -> torch.Tensor:
    """``sqrt(dt) sigma(x, u) xi`` (generic matmul, used by the rk4 integrator)."""
    sig = system.diffusion(x, u)
    return (system.dt ** 0.5) * (sig @ xi.unsqueeze(-1)).squeeze(-1)


def _rk4_flow(system: System, policy: Policy, n_rem: torch.Tensor, x: torch.Tensor,
              u0: torch.Tensor, substeps: int) -> torch.Tensor:
    """RK4 over one ``dt`` of ``dx/dt = f(x, policy(n, x))``, the policy re-evaluated per stage."""
    h = system.dt / substeps
    f = system.drift
    for s in range(substeps):
        k1 = f(x, u0 if s == 0 else policy(n_rem, x))
        x2 = x + (0.5 * h) * k1
        k2 = f(x2, policy(n_rem, x2))
        x3 = x + (0.5 * h) * k2
        k3 = f(x3, policy(n_rem, x3))
        x4 = x + h * k3
        k4 = f(x4, policy(n_rem, x4))
        x = x + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
    return x


def safety_probability(
    system: System,
    policy: Policy,
    starts: torch.Tensor,
    n_steps: int,
    paths: int,
    *,
    integrator: str = "euler",
    substeps: int = 10,
    generator: torch.Generator,
    batch_size: int = 2**20,
    dtype: torch.dtype = torch.float64,
    chunk: int | None = CHUNK,
    progress: Callable[[int, int], None] | None = None,
    threads: int | None = None,
    noise: str = NOISE,
) -> tuple[np.ndarray, np.ndarray]:
    """Monte Carlo estimate of ``Psi^u(N dt, x)`` for every start ``x``: the probability of the
    system's problem under the policy.

    Safety: a path succeeds iff ``X_0 .. X_N`` are all in ``C`` (``N + 1`` checks,
    ``N = n_steps``; ``n_steps = 0`` gives ``p = 1[x0 in C]``). Reach-avoid: a path succeeds iff
    some ``X_k``, ``k <= N``, is in ``T`` with ``X_0 .. X_k`` in ``C`` (``X_0`` in ``T``
    succeeds at once). A path that has left ``C`` (or reached ``T``) is dropped from the
    simulation; a non-finite state counts as unsafe.

    Integrators (a named setting: compare only numbers computed with the same one):

    * ``"euler"``: one Euler--Maruyama step per ``dt``, the control ``u_k = policy(N - k, X_k)``
      held constant over the step: ``X_{k+1} = system.step_euler(X_k, u_k, xi_k)``, i.e.
      ``X_k + dt f(X_k, u_k) + sqrt(dt) sigma(X_k, u_k) xi_k``. This is the training environment.
    * ``"rk4"``: the deterministic flow ``dx/dt = f(x, policy(N - k, x))`` is integrated over
      ``[k dt, (k+1) dt]`` with ``substeps`` classical RK4 substeps, **the policy re-evaluated at
      every RK stage** (the remaining-step argument stays ``N - k`` within the step); then the
      noise increment ``sqrt(dt) sigma(X_k, u_k) xi_k`` with ``u_k = policy(N - k, X_k)`` is
      added once per ``dt``. This mimics the paper's nominal-controller map (ode45 over each
      ``dt`` with the control evaluated inside the solver, then the noise added). Only the
      states ``X_k`` at multiples of ``dt`` are checked for safety.

    Args:
        system: the controlled SDE and its safe set.
        policy: ``policy(n_remaining [B], x [B, n]) -> u [B, m]``.
        starts: start states ``[S, n]``.
        n_steps: ``N >= 0``.
        paths: paths per start ``M >= 1``.
        integrator: ``"euler"`` or ``"rk4"``.
        substeps: RK4 substeps per ``dt`` (``rk4`` only).
        generator: the torch random generator (all noise is drawn from it, so a seeded generator
            and the same arguments repeat the result exactly).
        batch_size: the number of paths simulated at once (bounds memory; start-path pairs are
            flattened, so one start's paths may span batches).
        dtype: the floating dtype of the simulation (states, the policy's input, the noise
            as the step uses it): float64 by default, the precision of the DP it is compared
            with; every evaluation (``pirl evaluate``, ``pirl montecarlo``, ``pirl solve``'s
            checks, ``pirl reproduce``) runs at the default. The dtype the noise is *drawn*
            in is ``noise``.
        chunk: the rows of one step's state handled at once (:data:`CHUNK` by default;
            None: the whole batch at once, as before issue 22): the policy and the step run on
            blocks of this many paths, which stay in the CPU's cache (README "Evaluation
            speed"). The noise is still drawn per step for the whole batch, so the numbers do
            not depend on it (tests/test_evaluate_speed.py).
        progress: called as ``progress(done_paths, total_paths)`` after every batch.
        threads: the blocks of a step run on this many Python threads, each with one torch
            thread (None: ``torch.get_num_threads()``); the numbers do not depend on it.
        noise: the dtype the noise is drawn in, a key of :data:`NOISE_DTYPES` (float32 by
            default, :data:`NOISE`; another stream than float64's).

    Returns:
        ``(p, se)``: float64 arrays ``[S]``, the safe fraction and ``sqrt(p (1 - p) / paths)``.
    """
    m = system.control_dim

    def one(n_rem: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
        u = policy(n_rem, x[0])
        if u.shape != (x.shape[1], m):
            raise ValueError(
                f"the policy returned shape {list(u.shape)}, expected [{x.shape[1]}, {m}]"
            )
        return u.unsqueeze(0)

    if getattr(policy, "block_rows", None):
        one.block_rows = policy.block_rows
    (p, se), = safety_probabilities(
        system, one, starts, n_steps, paths,
        integrator=integrator, substeps=substeps, generators=[generator],
        batch_size=batch_size, dtype=dtype, chunk=chunk, progress=progress, threads=threads,
        noise=noise)
    return p, se


def safety_probabilities(
    system: System,
    policy: StreamsPolicy,
    starts: torch.Tensor,
    n_steps: int,
    paths: int,
    *,
    generators: Sequence[torch.Generator],
    integrator: str = "euler",
    substeps: int = 10,
    batch_size: int = 2**20,
    dtype: torch.dtype = torch.float64,
    chunk: int | None = CHUNK,
    progress: Callable[[int, int], None] | None = None,
    threads: int | None = None,
    noise: str = NOISE,
) -> list[tuple[np.ndarray, np.ndarray]]:
    """:func:`safety_probability` of ``J = len(generators)`` policies at once, in lockstep: one
    call of ``policy`` per block of a step serves all of them (an ensemble's members through
    one batched network forward, issue 22 item 3).

    Stream ``j`` is simulated exactly as :func:`safety_probability` simulates it alone with
    ``generators[j]``: the same batches of start-path pairs, its own noise drawn per step for
    its own surviving paths (``randn(b_j, w)``), dropped paths dropped from its rows only, so
    its ``(p, se)`` are bit for bit those of a standalone run (the policy's row ``j`` must be
    stream ``j``'s policy and depend on nothing but its own rows: rows of one stream are
    padded with zeros up to the longest stream's block, and those outputs are discarded).

    ``policy(n_remaining [L], x [J, L, n]) -> u [J, L, m]``. A policy with the attribute
    ``streams = True`` is called as ``policy(n_remaining, x [J', L, n], streams)`` with only
    the ``J'`` streams that still have rows in the block (``streams``: their indices, a
    ``LongTensor [J']``), so that streams whose paths have all ended cost nothing.
    ``chunk`` (None: whole batches) bounds the rows of a block over all streams: each stream
    hands over ``max(MIN_CHUNK, chunk // J)`` rows at once (rounded up to 16); a policy with
    an attribute ``block_rows`` lowers ``chunk`` to it.
    ``threads``, ``noise``: as for :func:`safety_probability`.
    Returns one ``(p, se)`` per stream.
    """
    if noise not in NOISE_DTYPES:
        raise ValueError(f"noise={noise!r} is unknown; allowed: {', '.join(NOISE_DTYPES)}")
    noise_dtype = NOISE_DTYPES[noise]
    if int(paths) != paths or paths < 1:
        raise ValueError(f"paths must be an integer >= 1, got {paths!r}")
    if int(n_steps) != n_steps or n_steps < 0:
        raise ValueError(f"n_steps must be an integer >= 0, got {n_steps!r}")
    if integrator not in INTEGRATORS:
        raise ValueError(f"unknown integrator {integrator!r}; allowed: {', '.join(INTEGRATORS)}")
    if int(substeps) != substeps or substeps < 1:
        raise ValueError(f"substeps must be an integer >= 1, got {substeps!r}")
    if int(batch_size) != batch_size or batch_size < 1:
        raise ValueError(f"batch_size must be an integer >= 1, got {batch_size!r}")
    paths, n_steps, substeps, batch_size = int(paths), int(n_steps), int(substeps), int(batch_size)
    starts = torch.as_tensor(starts).to(dtype)
    if starts.ndim != 2 or starts.shape[1] != system.state_dim:
        raise ValueError(
            f"starts must have shape [S, {system.state_dim}], got {list(starts.shape)}"
        )
    n_starts = int(starts.shape[0])
    J = len(generators)
    if J < 1:
        raise ValueError("need at least one generator (one per policy)")
    chunk = batch_size if chunk is None else chunk
    if int(chunk) != chunk or chunk < 1:
        raise ValueError(f"chunk must be an integer >= 1, got {chunk!r}")
    # a policy may ask for smaller blocks (``block_rows``: an ensemble's policy whose forward
    # multiplies the rows, jobs/critic.py)
    chunk = min(chunk, int(getattr(policy, "block_rows", None) or chunk))
    # rows per stream and block, a multiple of 16 (the network's row alignment)
    chunk = -(-max(min(int(chunk), MIN_CHUNK), int(chunk) // J) // 16) * 16
    subsets = bool(getattr(policy, "streams", False))
    total = n_starts * paths
    w, m, n = system.noise_dim, system.control_dim, system.state_dim
    counts = torch.zeros(J, n_starts, dtype=torch.long)

    def control(n_rem: torch.Tensor, x: torch.Tensor, streams: torch.Tensor | None
                ) -> torch.Tensor:
        """The controls of streams ``streams`` (None: all) at their rows ``x [J', L, n]``,
        checked: ``[J', L, m]``."""
        u = policy(n_rem, x) if streams is None else policy(n_rem, x, streams)
        if u.shape != (x.shape[0], x.shape[1], m):
            raise ValueError(f"the policy returned shape {list(u.shape)}, expected "
                             f"[{x.shape[0]}, {x.shape[1]}, {m}]")
        return u.to(x.dtype)

    def step(n_rem: torch.Tensor, x: torch.Tensor, xi: torch.Tensor,
             streams: torch.Tensor | None = None) -> torch.Tensor:
        """One step of the rows ``x [J', L, n]`` of streams ``streams`` (None: all) with noise
        ``xi [J', L, w]``."""
        Jb, L = x.shape[0], x.shape[1]
        u = control(n_rem, x, streams).reshape(Jb * L, m)
        xf, xif = x.reshape(Jb * L, n), xi.reshape(Jb * L, w).to(x.dtype)
        if integrator == "euler":
            return system.step_euler(xf, u, xif)
        noise = _noise_increment(system, xf, u, xif)
        # every RK stage of the step has the same steps to go (n_rem) for every row
        flat = lambda _n, y: control(n_rem, y.view(Jb, L, n), streams).reshape(  # noqa: E731
            Jb * L, m)
        return system.wrap(_rk4_flow(system, flat, n_rem, xf, u, substeps) + noise)

    reach = system.reach
    # the blocks of a step are independent (their noise is drawn before): with T > 1 torch
    # threads they run on T Python threads, one torch thread each (torch releases the GIL in
    # its kernels), which uses the cores better than T threads inside each small kernel; every
    # block is computed by the same single-threaded kernels either way, so no number changes
    torch_threads = torch.get_num_threads()
    workers = torch_threads if threads is None else int(threads)
    pool = ThreadPoolExecutor(workers) if workers > 1 else None
    if pool is not None:
        torch.set_num_threads(1)

    def each(fn: Callable[[int], object]) -> list:
        """``[fn(j) for j in range(J)]``, on the pool where there is one (the streams'
        generators, rows and counts are their own)."""
        if pool is None or J == 1:
            return [fn(j) for j in range(J)]
        return list(pool.map(fn, range(J)))

    try:
        with torch.no_grad():
            for r0 in range(0, total, batch_size):
                r1 = min(total, r0 + batch_size)
                # the start index of each path
                sidx = torch.arange(r0, r1, dtype=torch.long) // paths
                x = starts[sidx]
                ok = system.is_safe(x)
                if reach:  # X_0 in T: reached at once
                    hit = ok & system.in_target(x)
                    counts += torch.bincount(sidx[hit], minlength=n_starts)
                    ok &= ~hit
                xs, sidxs = [x[ok]] * J, [sidx[ok]] * J
                for k in range(n_steps):
                    sizes = [int(a.shape[0]) for a in xs]
                    if max(sizes) == 0:
                        break
                    # each stream's noise for its own surviving paths (as a standalone run
                    # draws it)
                    xis = each(lambda j, sizes=sizes: torch.randn(  # noqa: E731
                        sizes[j], w, generator=generators[j], dtype=noise_dtype)
                        if sizes[j] else None)
                    new = [torch.empty_like(a) for a in xs]

                    def block(c0: int, k: int = k, sizes: list = sizes, xs: list = xs,
                              xis: list = xis, new: list = new) -> None:
                        """Rows ``c0 .. c0 + chunk`` of every stream one step on (into ``new``)."""
                        lens = [max(0, min(b, c0 + chunk) - c0) for b in sizes]
                        L = max(lens)
                        n_rem = torch.full((L,), n_steps - k, dtype=torch.long)
                        if J == 1:
                            y = step(n_rem, xs[0][c0:c0 + L][None], xis[0][c0:c0 + L][None])
                            new[0][c0:c0 + L] = y
                            return
                        # the streams with rows in this block (all of them for a policy that
                        # cannot take a subset); the others' rows are zeros, outputs discarded
                        act = [j for j, ln in enumerate(lens) if ln or not subsets]
                        xb = torch.zeros(len(act), L, n, dtype=dtype)
                        xib = torch.zeros(len(act), L, w, dtype=dtype)
                        for i, j in enumerate(act):
                            if lens[j]:
                                xb[i, :lens[j]] = xs[j][c0:c0 + lens[j]]
                                xib[i, :lens[j]] = xis[j][c0:c0 + lens[j]]
                        sub = torch.tensor(act, dtype=torch.long) if subsets else None
                        y = step(n_rem, xb, xib, sub).view(len(act), L, n)
                        for i, j in enumerate(act):
                            if lens[j]:
                                new[j][c0:c0 + lens[j]] = y[i, :lens[j]]

                    block = torch.no_grad()(block)  # grad mode is per thread
                    blocks = range(0, max(sizes), chunk)
                    if pool is not None and len(blocks) > 1:
                        list(pool.map(block, blocks))  # disjoint rows of ``new``; re-raises
                    else:
                        for c0 in blocks:
                            block(c0)
                    def settle(j: int, sizes: list = sizes, new: list = new, xs: list = xs,
                               sidxs: list = sidxs, counts: torch.Tensor = counts) -> None:
                        """Stream ``j``'s paths that left C (or reached T) leave its rows."""
                        if not sizes[j]:
                            return
                        x, sidx = new[j], sidxs[j]
                        ok = system.is_safe(x)
                        if reach:
                            hit = ok & system.in_target(x)
                            if bool(hit.any()):
                                counts[j] += torch.bincount(sidx[hit], minlength=n_starts)
                                ok &= ~hit
                        if not bool(ok.all()):
                            x, sidx = x[ok], sidx[ok]
                        xs[j], sidxs[j] = x, sidx

                    each(settle)
                if not reach:  # safe to the end
                    for j in range(J):
                        counts[j] += torch.bincount(sidxs[j], minlength=n_starts)
                if progress is not None:
                    progress(r1 * J, total * J)
    finally:
        if pool is not None:
            pool.shutdown()
            torch.set_num_threads(torch_threads)
    out = []
    for j in range(J):
        p = counts[j].to(torch.float64).numpy() / paths
        out.append((p, np.sqrt(p * (1.0 - p) / paths)))
    return out
