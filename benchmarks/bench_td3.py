"""Benchmark of the TD3-PIRL update (issue 13, "Speed"): naive autograd baseline vs ours.

    .venv/bin/python benchmarks/bench_td3.py [--quick] [--threads N] [--systems a,b,c] [--profile]

For every system (default: the paper's ``beard``; ``system=<name>``, ``algorithm=td3_pirl``
with its sizes: 64 data / 128 PDE / 64 boundary points) it times

- ``naive``: one run of the same TD3-PIRL update written the straightforward way:
  ``torch.nn.Sequential`` actor ``1 + n -> hidden -> m`` (squashed into the control box,
  ``u = c + r tanh(z)``) and twin critics ``1 + n + m -> hidden -> 1`` (tanh), target copies
  of all three, ``torch.optim.Adam`` for the critics and for the actor, a replay memory, one
  environment step per update (epsilon-uniform, else Gaussian exploration around the actor,
  clipped to the box); the TD target with target-policy smoothing and clipped double Q
  (``y = r + (1 - done) min_i Qhat_i(s', clip(pi_hat(s') + clip(eps), box))``); per critic the
  data term, the PDE residual ``-dQ/dh + dQ/dx . f(x, a*) + 1/2 sum_j sigma_j^T Hess_x Q sigma_j``
  at ``S_P`` with ``a* = pi(s)`` detached, by autograd double backward w.r.t. the state part
  ``[h, x]`` of the critic's input (one Hessian-vector product per noise column ``sigma_j`` of
  ``sigma(x, a*)``, ``create_graph=True``), and the boundary conditions at ``S_B`` on actions
  drawn uniformly from the box; one Adam step of both critics on ``sum_i (L_D + lam L_P +
  mu L_B)(Q_i)``; every ``policy_delay``-th update one Adam step of the actor on
  ``-mean Q_1(s, pi(s))`` (``loss.backward()``, as the reference TD3 code) and the soft
  update (``eta``) of the three target networks;
- ``ours_K1``, ``ours_K8``: :meth:`pirl_cli.learn.td3.TD3Trainer.step` (environment step + update of
  K members at once), reported per update per seed (step time / K), after ``learning_starts``
  (every timed step updates) and a warm-up.

On the way it checks, per system, that

- our path is the fused one: every ``TD3Trainer.step`` makes one update per member through
  :func:`pirl_cli.learn.losses.fused_terms_and_grad` (one call) and never calls the reference
  implementations (``reference_loss_terms``, ``reference_pde_residual``,
  ``EnsembleMLP.reference_jet``);
- the naive update and ours compute the same mathematics on one update of our trainer (K = 1):
  its sampled batch (replay sample, ``S_P``, ``S_B`` with their box actions, target noise) and
  its weights before the step are fed to the naive update's own functions, which must give the
  same ``a* = pi(S_P)``, TD targets, critic loss terms (data, PDE, boundary of each twin) and
  critic gradients, and (on a step where the actor is due) the same actor gradient; in float64
  (tight) and float32 (the training dtype; loose).

A slow path or a disagreement is printed loudly (``!!!``) and makes the exit status 1.

Timings are *interleaved*: round-robin blocks of steps over every contender of every system,
repeated, so load from other processes hits all alike; medians over blocks (minima printed
too). Prints ``name = value`` lines, then a Markdown table and whether the issue's target
(ours at K = 8 at least 5x faster per seed than naive) is met. ``--profile`` adds a
``torch.profiler`` / ``cProfile`` breakdown of our step at K = 8.
"""

from __future__ import annotations

import copy
import cProfile
import io
import pstats
import time

import torch
from harness import (
    NaiveEpisodes,
    NaiveMemory,
    Sentinels,
    exit_on_problems,
    loud,
    mlp,
    naive_vs_ours,
    out,
    parse_systems,
    preamble,
    rel,
    system_parser,
    table_row,
    time_contenders,
    warm_naive,
    warmed_trainer,
)
from harness import compose_cfg as _compose
from torch import nn

import pirl_cli.learn.td3 as td3_mod
from pirl_cli.config import validate_train
from pirl_cli.learn import problem
from pirl_cli.learn.model import EnsembleMLP
from pirl_cli.learn.td3 import TD3Trainer

SYSTEMS = ["beard"]
# td3_pirl's default sizes (those of the tuned DQN-PIRL default: 64 data / 128 PDE / 64
# boundary), spelled out so that the numbers stay comparable across default changes
SIZES = ["algorithm=td3_pirl", "algorithm.batch_data=64", "algorithm.batch_pde=128",
         "algorithm.batch_boundary=64",
         # the TD3-PIRL that the naive baseline writes out (the PDE at a* = pi(s), the boundary
         # terms, clipped double-Q targets from the target actor): td3_pirl's defaults before
         # issue 23 (now the Bellman term, the grid's max, the twins' mean, clipped targets)
         "algorithm.physics=pde", "algorithm.mu=1.0", "algorithm.target_max=actor",
         "algorithm.target_q=min", "algorithm.clip_targets=false", "algorithm.eta=1e-3"]
TARGET = 5.0  # the target: ours at K = 8 at least 5x faster per seed


def compose_cfg(system: str, *overrides: str):
    return _compose(f"system={system}", *SIZES, *overrides)


# --- the naive baseline -----------------------------------------------------------------------
class NaiveTD3(NaiveEpisodes):
    """One TD3-PIRL run of any system, written the straightforward way (module docstring)."""

    def __init__(self, cfg, seed: int = 0):
        d = validate_train(cfg)
        self.system = s = d["system"]
        a = cfg.algorithm
        self.n_x, self.w, self.m = s.state_dim, s.noise_dim, s.control_dim
        self.s_dim = 1 + s.state_dim
        self.lam, self.mu, self.tau, self.N_D = float(d["lam"]), float(cfg.mu), \
            float(cfg.tau), d["n_tau_D"]
        self.eta, self.eps, self.eps_decay, self.eps_min = float(a.eta), float(a.eps_start), \
            float(a.eps_decay), float(a.eps_min)
        self.nD, self.nP, self.nB = int(a.batch_data), int(a.batch_pde), int(a.batch_boundary)
        self.eps_B, self.lateral = float(a.boundary_eps), float(a.boundary_lateral)
        self.learning_starts = int(a.learning_starts)
        self.policy_delay = int(a.policy_delay)
        self.explore_noise = float(a.explore_noise)
        self.target_noise, self.target_clip = float(a.target_noise), float(a.target_noise_clip)
        self.dtype = dtype = getattr(torch, cfg.dtype)
        self.gen = torch.Generator().manual_seed(seed)
        torch.manual_seed(seed)
        hidden = [int(h) for h in cfg.network.hidden]
        act = cfg.network.activation
        self.q1 = mlp([self.s_dim + self.m, *hidden, 1], act, dtype)
        self.q2 = mlp([self.s_dim + self.m, *hidden, 1], act, dtype)
        self.actor = mlp([self.s_dim, *hidden, self.m], act, dtype)
        self.q1_t, self.q2_t = copy.deepcopy(self.q1), copy.deepcopy(self.q2)
        self.actor_t = copy.deepcopy(self.actor)
        self.opt = torch.optim.Adam([*self.q1.parameters(), *self.q2.parameters()], lr=a.lr)
        self.opt_actor = torch.optim.Adam(self.actor.parameters(), lr=a.actor_lr)
        self.z_penalty, self.z_max = float(a.presquash_penalty), float(a.presquash_max)
        box = s.control_box.to(dtype)
        self.lo, self.hi = box[:, 0], box[:, 1]
        self.centre, self.half = (self.hi + self.lo) / 2, (self.hi - self.lo) / 2
        self.mem = NaiveMemory(int(a.replay_capacity), self.s_dim, dtype, (self.m,), dtype)
        self.updates = 0
        self.n, self.x, self.start = None, None, None

    def pi(self, actor: nn.Module, s: torch.Tensor) -> torch.Tensor:
        return self.centre + self.half * torch.tanh(actor(s))

    def act(self, s_cur: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Uniform in the box with probability eps, else the actor plus clipped Gaussian
        exploration noise; the control is both what is stored and what is applied."""
        with torch.no_grad():
            u_pi = self.pi(self.actor, s_cur)
        if float(self._u(1)) < self.eps:
            a = self.lo + (self.hi - self.lo) * self._u(self.m)
        else:
            a = torch.clamp(u_pi + self.explore_noise * self.half * self._randn(self.m),
                            min=self.lo, max=self.hi)
        return a, a

    # the pieces of the update (also called by the agreement check) ---------------------------
    def td_target(self, r, s2, done, xi) -> torch.Tensor:
        """Target-policy smoothing (``xi`` standard normal ``[nD, m]``) and clipped double Q."""
        with torch.no_grad():
            c = self.target_clip * self.half
            eps = torch.clamp(self.target_noise * self.half * xi, min=-c, max=c)
            a2 = torch.clamp(self.pi(self.actor_t, s2) + eps, min=self.lo, max=self.hi)
            inp = torch.cat((s2, a2), -1)
            q2 = torch.min(self.q1_t(inp), self.q2_t(inp)).squeeze(-1)
            return torch.where(done, r, r + q2)

    def critic_terms(self, q: nn.Module, s_D, a_D, y_D, s_P, u_P, s_B, a_B, t_B):
        """``(L_D, L_P, L_B)`` of critic ``q``: the PDE residual in ``s = [h, x]`` by autograd
        double backward with ``a* = u_P`` a constant, one Hessian-vector product per noise
        column."""
        s = self.system
        q_D = q(torch.cat((s_D, a_D), -1)).squeeze(-1)
        loss_D = ((q_D - y_D) ** 2).mean()
        sP = s_P.detach().clone().requires_grad_(True)
        u = u_P.detach()
        qP = q(torch.cat((sP, u), -1)).squeeze(-1)
        (g,) = torch.autograd.grad(qP.sum(), sP, create_graph=True)
        x = sP[:, 1:].detach()
        sig = s.diffusion(x, u)  # [B, n, w]: columns are the noise directions
        trace = torch.zeros_like(qP)
        for j in range(self.w):
            col = sig[:, :, j]
            (hv,) = torch.autograd.grad((g[:, 1:] * col).sum(), sP, create_graph=True)
            trace = trace + (hv[:, 1:] * col).sum(-1)  # sigma_j^T Hess_x Q sigma_j
        w_p = -g[:, 0] + (g[:, 1:] * s.drift(x, u)).sum(-1) + 0.5 * trace
        loss_P = (w_p**2).mean()
        q_B = q(torch.cat((s_B, a_B), -1)).squeeze(-1)
        loss_B = ((q_B - t_B) ** 2).mean()
        return loss_D, loss_P, loss_B

    def actor_loss(self, s_D) -> torch.Tensor:
        """``-mean Q_1(s, pi(s)) + beta mean relu(|z| - z_max)^2`` (the pre-squash penalty of
        ``algorithm.presquash_penalty``, as TD3Trainer.actor_loss)."""
        z = self.actor(s_D)
        loss = -self.q1(torch.cat((s_D, self.centre + self.half * torch.tanh(z)), -1)).mean()
        if self.z_penalty > 0:
            loss = loss + self.z_penalty * torch.relu(z.abs() - self.z_max).square().mean()
        return loss

    def sample_PB(self):
        s = self.system
        s_P = problem.pde_points(s, self.tau, self._u(self.nP, self.s_dim))
        s_B, t_B = problem.boundary_points(s, self.tau, self._u(self.nB, 2 + self.n_x),
                                           self.eps_B, self.lateral)
        a_B = self.lo + (self.hi - self.lo) * self._u(self.nB, self.m)
        return s_P, s_B, a_B, t_B

    def update(self) -> None:
        idx = torch.randint(0, self.mem.size, (self.nD,), generator=self.gen)
        b = {k: v[idx] for k, v in self.mem.buf.items()}
        y = self.td_target(b["r"], b["s2"], b["done"], self._randn(self.nD, self.m))
        s_P, s_B, a_B, t_B = self.sample_PB()
        with torch.no_grad():
            u_P = self.pi(self.actor, s_P)
        loss = 0.0
        for q in (self.q1, self.q2):
            lD, lP, lB = self.critic_terms(q, b["s"], b["a"], y, s_P, u_P, s_B, a_B, t_B)
            loss = loss + lD + self.lam * lP + self.mu * lB
        self.opt.zero_grad()
        loss.backward()
        self.opt.step()
        self.updates += 1
        if self.updates % self.policy_delay == 0:
            self.opt_actor.zero_grad()
            self.actor_loss(b["s"]).backward()
            self.opt_actor.step()
            with torch.no_grad():
                for net, tgt in ((self.q1, self.q1_t), (self.q2, self.q2_t),
                                 (self.actor, self.actor_t)):
                    for p, pt in zip(net.parameters(), tgt.parameters(), strict=True):
                        pt.lerp_(p, self.eta)


# --- ours -------------------------------------------------------------------------------------
def ours(name: str, K: int, *overrides: str) -> TD3Trainer:
    return warmed_trainer(compose_cfg(name, f"num_seeds={K}", *overrides))


# ``fused``: ``pirl_cli.learn.td3``'s name, on the hot path
ORIG_FUSED = td3_mod.fused_terms_and_grad
SENT = Sentinels("fused")


def check_fused_path(name: str, tr: TD3Trainer, steps: int = 30) -> bool:
    """``TD3Trainer.step`` updates every member once per step, by one fused call."""
    K = tr.K
    ws = tr._step_inputs().workspace
    ok = True
    if not (tr.with_pde and ws.nc == tr.nP and ws.w == tr.system.noise_dim):
        loud(f"{name} K={K}: the workspace is not the full PDE one: "
             f"with_pde={tr.with_pde} nc={ws.nc} w={ws.w}")
        ok = False
    c0, u0 = dict(SENT.calls), tr.updates.clone()
    SENT.wrap_hot("fused", td3_mod, "fused_terms_and_grad")
    try:
        for _ in range(steps):
            tr.step(10**9)
    finally:
        SENT.unwrap_hot()
    d = {k: SENT.calls[k] - c0[k] for k in SENT.calls}
    n_upd = tr.updates - u0
    out(f"{name}_K{K}_fused_calls_in_{steps}_steps", d["fused"])
    if d["fused"] != steps or bool((n_upd != steps).any()):
        loud(f"{name} K={K}: {steps} steps made {n_upd.tolist()} updates per member and "
             f"{d['fused']} fused calls (expected {steps} each)")
        ok = False
    bad = {k: d[k] for k in SENT.REFERENCE if d[k]}
    if bad:
        loud(f"{name} K={K}: SLOW PATH: TD3Trainer.step called the reference {bad}")
        ok = False
    return ok


# --- the agreement check ----------------------------------------------------------------------

def _load(net: nn.Sequential, model: EnsembleMLP, theta_row: torch.Tensor, cols: int) -> None:
    """Our member's weights (row ``theta_row [P]``) into ``net``; the last layer's first
    ``cols`` outputs (the spare output column of a one-output network is dropped)."""
    lin = [m for m in net if isinstance(m, nn.Linear)]
    layers = model.layers(theta_row.detach()[None])
    with torch.no_grad():
        for i, (m, (W, b)) in enumerate(zip(lin, layers, strict=True)):
            c = cols if i == len(lin) - 1 else W.shape[-1]
            m.weight.copy_(W[0, :, :c].T)
            m.bias.copy_(b[0, 0, :c])


def _ours_layout(model: EnsembleMLP, flat_row: torch.Tensor, cols: int) -> torch.Tensor:
    """Our gradient row ``[P]`` restricted to the naive network's parameters, in the order of
    :func:`_naive_grad`."""
    layers = model.layers(flat_row[None])
    parts = []
    for i, (W, b) in enumerate(layers):
        c = cols if i == len(layers) - 1 else W.shape[-1]
        parts += [W[0, :, :c].reshape(-1), b[0, 0, :c]]
    return torch.cat(parts)


def _naive_grad(nets: list[nn.Sequential]) -> list[torch.Tensor]:
    """Each network's ``.grad`` in the layout of :func:`_ours_layout` (``W [in, out]``)."""
    res = []
    for net in nets:
        parts = []
        for m in net:
            if isinstance(m, nn.Linear):
                parts += [m.weight.grad.T.reshape(-1), m.bias.grad]
        res.append(torch.cat(parts))
    return res


def check_agreement(name: str, dtype: str) -> bool:
    """One update of our trainer (K = 1) against the naive update's functions on the same
    inputs and weights (module docstring)."""
    tr = ours(name, 1, f"dtype={dtype}")
    nv = NaiveTD3(compose_cfg(name, f"dtype={dtype}"))
    K, m = tr.K, tr.control_dim
    while int(tr.updates[0] + 1) % tr.policy_delay:  # the checked update has an actor step
        tr.step(10**9)
    theta0, theta_hat0 = tr.theta.detach().clone(), tr.theta_hat.clone()
    phi0, phi_hat0 = tr.phi.detach().clone(), tr.phi_hat.clone()
    cap: dict = {}
    orig_sample, orig_actor_step = tr.replay.sample, tr.opt_actor.step

    def sample(u):
        res = orig_sample(u)
        cap["batch"] = [t.clone() for t in res]
        return res

    def fused(ws, system, theta, q_B, **kw):
        cap["s_B"] = ws.s_BP[:, :tr.nB].clone()
        cap["kw"] = {k: (v.clone() if isinstance(v, torch.Tensor) else v) for k, v in kw.items()}
        terms, grad = ORIG_FUSED(ws, system, theta, q_B, **kw)
        cap["terms"], cap["grad"] = terms.clone(), grad.clone()
        return terms, grad

    def actor_step(g, due):
        cap["g_phi"] = g.clone()
        return orig_actor_step(g, due)

    tr.replay.sample, tr.opt_actor.step = sample, actor_step
    td3_mod.fused_terms_and_grad = fused
    try:
        tr.step(10**9)
    finally:
        td3_mod.fused_terms_and_grad = ORIG_FUSED
        del tr.replay.sample, tr.opt_actor.step
    hs = tr._inputs
    xi = hs.at(hs.target_xi, hs.row(tr.streams.pos))[0]  # the row this step used
    if not {"batch", "kw", "g_phi"} <= cap.keys():
        loud(f"{name} {dtype}: the checked step did not update the critics and the actor "
             f"({sorted(cap)})")
        return False
    # the naive networks with our weights before the step
    crit, act = tr.critic, tr.actor
    _load(nv.q1, crit, theta0[0], 1)
    _load(nv.q2, crit, theta0[K], 1)
    _load(nv.q1_t, crit, theta_hat0[0], 1)
    _load(nv.q2_t, crit, theta_hat0[K], 1)
    _load(nv.actor, act, phi0[0], m)
    _load(nv.actor_t, act, phi_hat0[0], m)
    s_D, a_D, r_D, s2_D, done_D = (t[0] for t in cap["batch"])
    kw = cap["kw"]
    n1 = tr.s_dim
    s_B, a_B = cap["s_B"][0, :, :n1], cap["s_B"][0, :, n1:]
    s_P = kw["s_P"][0, :, :n1]
    u_P, y, t_B = kw["u_P"][0], kw["y_D"][0], kw["target_B"][0]
    errs: dict[str, float] = {}
    # inputs: the critics see [S_D, a_D] and the actor's a* at S_P
    errs["inputs"] = rel(kw["s_D"][0], torch.cat((s_D, a_D), -1))
    with torch.no_grad():
        errs["a_star"] = rel(nv.pi(nv.actor, s_P), u_P)
    errs["td_target"] = rel(nv.td_target(r_D, s2_D, done_D, xi), y)
    # the critics' loss terms and gradients (each twin)
    lam, mu = tr.lam, tr.mu
    nv.opt.zero_grad()
    total = 0.0
    naive_terms = []
    for q in (nv.q1, nv.q2):
        lD, lP, lB = nv.critic_terms(q, s_D, a_D, y, s_P, u_P, s_B, a_B, t_B)
        naive_terms.append(torch.stack((lD, lP, lB)).detach())
        total = total + lD + lam * lP + mu * lB
    total.backward()
    g_naive = _naive_grad([nv.q1, nv.q2])
    for i, twin in enumerate(("Q1", "Q2")):
        ours_t = cap["terms"][i * K, :3]
        errs[f"{twin}_terms"] = max(rel(naive_terms[i][c:c + 1], ours_t[c:c + 1])
                                    for c in range(3))
        errs[f"{twin}_grad"] = rel(g_naive[i], _ours_layout(crit, cap["grad"][i * K], 1))
    out(f"{name}_{dtype}_check_terms_Q1_data_pde_boundary",
        " ".join(f"{v:.6g}" for v in cap["terms"][0, :3].tolist()))
    # the actor: -mean Q_1(s, pi(s)) with the critic after its step (ours: tr.theta now)
    _load(nv.q1, crit, tr.theta.detach()[0], 1)
    nv.opt_actor.zero_grad()
    nv.actor_loss(s_D).backward()
    errs["actor_grad"] = rel(_naive_grad([nv.actor])[0], _ours_layout(act, cap["g_phi"][0], m))
    tol = {"float64": (1e-10, 1e-9), "float32": (1e-4, 1e-3)}[dtype]
    ok = True
    if not float(cap["terms"][0, 1]) > 0:
        loud(f"{name} {dtype}: the PDE term of the check batch is "
             f"{float(cap['terms'][0, 1])}: not exercised")
        ok = False
    if not float(cap["g_phi"].abs().max()) > 0:
        loud(f"{name} {dtype}: the actor gradient of the check step is zero: not exercised")
        ok = False
    for key, e in errs.items():
        t = tol[1] if key.endswith("grad") else tol[0]
        out(f"{name}_{dtype}_check_{key}_naive_vs_ours_rel_err", e)
        if not e <= t:
            loud(f"{name} {dtype}: naive and ours DISAGREE on {key}: relative error {e:.3g} "
                 f"(tol {t:g})")
            ok = False
    return ok


# --- timing and profiling ---------------------------------------------------------------------
def profile(tr: TD3Trainer, steps: int = 200) -> None:
    """Where our step's time goes: torch.profiler's operators, then cProfile's functions."""
    from torch.profiler import ProfilerActivity
    from torch.profiler import profile as tprofile

    print(f"\n--- profile of TD3Trainer.step, K = {tr.K}, {steps} steps ---")
    with tprofile(activities=[ProfilerActivity.CPU]) as prof:
        for _ in range(steps):
            tr.step(10**9)
    print(prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=25))
    pr = cProfile.Profile()
    pr.enable()
    for _ in range(steps):
        tr.step(10**9)
    pr.disable()
    s = io.StringIO()
    pstats.Stats(pr, stream=s).sort_stats("cumulative").print_stats(r"pirl_cli", 30)
    print(s.getvalue())
    s = io.StringIO()
    pstats.Stats(pr, stream=s).sort_stats("tottime").print_stats(25)
    print(s.getvalue())


def main() -> None:
    ap = system_parser(__doc__, SYSTEMS)
    ap.add_argument("--profile", action="store_true",
                    help="also profile our step at K = 8 on the first system")
    opt, names = parse_systems(ap)
    t_start = time.perf_counter()
    reps = 9 if opt.quick else 15
    n_steps = {"naive": 30, "ours_K1": 90, "ours_K8": 40} if opt.quick else \
        {"naive": 60, "ours_K1": 180, "ours_K8": 80}
    preamble(SIZES, reps, n_steps)
    SENT.install_reference()

    contenders, steps, dims, status, trainers_of = {}, {}, {}, {}, {}
    for name in names:
        cfg = compose_cfg(name)
        naive = NaiveTD3(cfg)
        dims[name] = warm_naive(name, naive, cfg, "control", naive.system.control_dim)
        out(f"{name}_control_box", naive.system.control_box.tolist())
        trainers = trainers_of[name] = {K: ours(name, K) for K in (1, 8)}
        ok = all([check_fused_path(name, trainers[K]) for K in (1, 8)])
        for dtype in ("float64", "float32"):
            ok = check_agreement(name, dtype) and ok
        status[name] = "ok" if ok else "PROBLEM"
        contenders[f"{name}/naive"] = naive.step
        for K, tr in trainers.items():
            contenders[f"{name}/ours_K{K}"] = (lambda t=tr: t.step(10**9))
        for k in n_steps:
            steps[f"{name}/{k}"] = n_steps[k]
    t, med = time_contenders(contenders, steps, reps, SENT)
    rows, met = [], {}
    for name in names:
        nv, k1, k8 = naive_vs_ours(name, t, med)
        met[name] = nv / k8 >= TARGET
        rows.append(table_row(name, dims[name], nv, k1, k8,
                              "met" if met[name] else "MISSED", status[name]))
    out("reference_calls_by_training", SENT.reference_calls())
    out("bench_total_s", time.perf_counter() - t_start)
    print()
    print(f"TD3-PIRL update, ms per update per seed, medians of {reps} interleaved blocks, "
          f"{torch.get_num_threads()} thread(s), torch {torch.__version__}; ratio = naive / ours")
    print()
    print("| system | state/noise/control dims | naive ms per update | ours K=1 ms (ratio) | "
          f"ours K=8 ms per seed (ratio) | {TARGET:g}x at K=8 | fused path and agreement |")
    print("|---|---|---|---|---|---|---|")
    print("\n".join(rows))
    print()
    for name in names:
        print(f"{name}: the {TARGET:g}x target at K=8 is "
              f"{'MET' if met[name] else 'NOT MET'}")
    if opt.profile:
        profile(trainers_of[names[0]][8])
    exit_on_problems()


if __name__ == "__main__":
    main()
