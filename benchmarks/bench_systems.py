"""Benchmark of the training update on every shipped system (issue 12, "Speed").

    .venv/bin/python benchmarks/bench_systems.py [--quick] [--threads N] [--systems a,b,c]

For every system (``system=<name>``, the tuned default ``algorithm=pirl`` with its sizes: 64 data
/ 128 PDE / 64 boundary points, the boundary conditions on every action) it times

- ``naive``: the update written the straightforward way, generalised from
  ``bench_update.py``'s ``Naive`` to any system: one ``torch.nn.Sequential`` ``1 + n -> hidden
  -> A``, ``torch.optim.Adam``, one environment step (reach-avoid semantics where the system is
  reach-avoid) and one gradient step per update, a replay memory, ``S_P`` and ``S_B`` from
  :func:`pirl_cli.learn.problem.pde_points` / :func:`~pirl_cli.learn.problem.boundary_points`, the
  PDE residual ``-dQ/dh + dQ/dx . f(x, a*) + 1/2 sum_j sigma_j^T Hess_x Q sigma_j`` by autograd
  double backward (one Hessian-vector product per noise column ``sigma_j`` of ``sigma(x, a*)``, with
  ``create_graph=True``), the boundary loss over every action;
- ``ours_K1``, ``ours_K8``: ``Trainer.step`` (environment step + update of K members at once),
  reported per update per seed (step time / K), after ``learning_starts`` (every timed step
  updates) and a warm-up.

On the way it checks, per system, that

- our path is the fused one: ``Trainer.step`` calls
:func:`pirl_cli.learn.losses.fused_terms_and_grad`
  once per update and never the reference implementations (``reference_loss_terms``,
  ``reference_pde_residual``,
  ``EnsembleMLP.reference_jet``, sentinels that count and call through; they stay in place while
  timing);
- the three implementations compute the same mathematics on one batch of the system's own
  ``S_D`` (from the naive replay memory), ``S_P``, ``S_B``: the fused function, the autograd
  reference :func:`pirl_cli.learn.losses.reference_loss_terms` and the naive update's loss (with
  the trainer's
  weights), terms and gradients, in float64 (tight) and the fused one in float32 (the training
  dtype; loose); for a diagonal sigma also the naive per-entry trace of ``bench_update.py``.

A slow path or a disagreement is printed loudly (``!!!``) and makes the exit status 1.

Timings are *interleaved*: round-robin blocks of steps over every contender of every system,
repeated, so load from other processes hits all alike; medians over blocks (minima printed
too). Prints ``name = value`` lines, then a Markdown table.
"""

from __future__ import annotations

import copy
import time

import torch
from harness import (
    NaiveEpisodes,
    NaiveMemory,
    Sentinels,
    activation_module,
    adam_and_soft_update,
    exit_on_problems,
    loud,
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

import pirl_cli.learn.dqn as dqn_mod
import pirl_cli.learn.losses as losses_mod
from pirl_cli.config import validate_train
from pirl_cli.learn import problem
from pirl_cli.learn.dqn import DQNTrainer
from pirl_cli.learn.model import EnsembleMLP
from pirl_cli.learn.workspace import JetWorkspace

SYSTEMS = ["beard", "interval", "reach1d", "pendulum", "dubins", "dubins_reach", "cartpole"]
# the tuned default's sizes (64 data / 128 PDE / 64 boundary), spelled out
SIZES = ["algorithm=pirl", "algorithm.batch_data=64", "algorithm.batch_pde=128",
         "algorithm.batch_boundary=64"]


def compose_cfg(system: str, *overrides: str):
    return _compose(f"system={system}", *SIZES, *overrides)


# --- sentinels: training must take the fused path (``pirl_cli.learn.dqn``'s name) and
# ``JetWorkspace.backward``, never the reference implementations -------------------------------
SENT = Sentinels("fused", "ws_backward")
ORIG_FUSED = dqn_mod.fused_terms_and_grad
ORIG_LOSS_TERMS = losses_mod.reference_loss_terms


def install_hot() -> None:
    SENT.wrap_hot("fused", dqn_mod, "fused_terms_and_grad")
    SENT.wrap_hot("ws_backward", JetWorkspace, "backward")


# --- the naive baseline -----------------------------------------------------------------------
class Naive(NaiveEpisodes):
    """One run of any system, written the straightforward way (see the module docstring)."""

    def __init__(self, cfg, seed: int = 0):
        d = validate_train(cfg)
        self.system = s = d["system"]
        a = cfg.algorithm
        self.n_x, self.w = s.state_dim, s.noise_dim
        self.d_in = d_in = 1 + s.state_dim
        self.lam, self.mu, self.tau, self.N_D = float(d["lam"]), float(cfg.mu), \
            float(cfg.tau), d["n_tau_D"]
        self.eta, self.eps, self.eps_decay, self.eps_min = a.eta, a.eps_start, a.eps_decay, \
            a.eps_min
        self.nD, self.nP, self.nB = int(a.batch_data), int(a.batch_pde), int(a.batch_boundary)
        self.eps_B, self.lateral = float(a.boundary_eps), float(a.boundary_lateral)
        self.boundary_all = a.get("boundary_actions", "greedy") == "all"
        self.learning_starts = int(a.learning_starts)
        self.dtype = dtype = getattr(torch, cfg.dtype)
        self.gen = torch.Generator().manual_seed(seed)
        torch.manual_seed(seed)
        widths = [d_in, *[int(h) for h in cfg.network.hidden], s.num_actions]
        layers: list[nn.Module] = []
        for i, (fi, fo) in enumerate(zip(widths[:-1], widths[1:], strict=True)):
            layers.append(nn.Linear(fi, fo, dtype=dtype))
            if i < len(widths) - 2:
                layers.append(activation_module(cfg.network.activation))
        self.net = nn.Sequential(*layers)
        self.target = copy.deepcopy(self.net)
        self.opt = torch.optim.Adam(self.net.parameters(), lr=a.lr)
        self.mem = NaiveMemory(int(a.replay_capacity), d_in, dtype)
        self.actions = s.actions.to(dtype)
        self.n, self.x, self.start = None, None, None

    def act(self, s_cur: torch.Tensor) -> tuple[int, torch.Tensor]:
        """Epsilon-greedy over the action set: the index (stored) and its control."""
        with torch.no_grad():
            a_greedy = int(self.net(s_cur).argmax())
        a = (int(self._u(1) * self.system.num_actions) if float(self._u(1)) < self.eps
             else a_greedy)
        return a, self.actions[a]

    def terms(self, net: nn.Module, s_D, a_D, y_D, s_P, a_P, s_B, t_B, a_B=None,
              per_entry: bool = False):
        """``(L_D, L_P, L_B)`` of ``net`` on one batch. The PDE residual by autograd double
        backward: one Hessian-vector product per noise column (``per_entry``: per Hessian
        diagonal entry, ``bench_update.py``'s version, valid for a diagonal sigma only)."""
        s = self.system
        q_D = net(s_D).gather(1, a_D[:, None]).squeeze(1)
        loss_D = ((q_D - y_D) ** 2).mean()
        s_P = s_P.detach().clone().requires_grad_(True)
        q = net(s_P).gather(1, a_P[:, None]).squeeze(1)
        (g,) = torch.autograd.grad(q.sum(), s_P, create_graph=True)
        x, u = s_P[:, 1:].detach(), s.actions.to(s_P.dtype)[a_P]
        sig = s.diffusion(x, u)  # [B, n, w]: columns are the noise directions
        trace = torch.zeros_like(q)
        if per_entry:
            sig2 = torch.diagonal(sig, dim1=-2, dim2=-1) ** 2
            for i in range(1, 1 + self.n_x):
                (h,) = torch.autograd.grad(g[:, i].sum(), s_P, create_graph=True)
                trace = trace + sig2[:, i - 1] * h[:, i]
        else:
            for j in range(self.w):
                col = sig[:, :, j]  # [B, n]
                (hv,) = torch.autograd.grad((g[:, 1:] * col).sum(), s_P, create_graph=True)
                trace = trace + (hv[:, 1:] * col).sum(-1)  # sigma_j^T Hess_x Q sigma_j
        w_p = -g[:, 0] + (g[:, 1:] * s.drift(x, u)).sum(-1) + 0.5 * trace
        loss_P = (w_p**2).mean()
        q_B = net(s_B)
        if a_B is None:  # every action
            loss_B = ((q_B - t_B[:, None]) ** 2).mean()
        else:
            loss_B = ((q_B.gather(1, a_B[:, None]).squeeze(1) - t_B) ** 2).mean()
        return loss_D, loss_P, loss_B

    def sample_PB(self):
        s = self.system
        s_P = problem.pde_points(s, self.tau, self._u(self.nP, self.d_in))
        s_B, t_B = problem.boundary_points(s, self.tau, self._u(self.nB, 2 + self.n_x),
                                           self.eps_B, self.lateral)
        return s_P, s_B, t_B

    def update(self) -> None:
        net = self.net
        idx = torch.randint(0, self.mem.size, (self.nD,), generator=self.gen)
        b = {k: v[idx] for k, v in self.mem.buf.items()}
        with torch.no_grad():
            y = torch.where(b["done"], b["r"], b["r"] + self.target(b["s2"]).max(-1).values)
        s_P, s_B, t_B = self.sample_PB()
        with torch.no_grad():
            a_P = net(s_P).argmax(-1)
            a_B = None if self.boundary_all else net(s_B).argmax(-1)
        loss_D, loss_P, loss_B = self.terms(net, b["s"], b["a"], y, s_P, a_P, s_B, t_B, a_B)
        loss = loss_D + self.lam * loss_P + self.mu * loss_B
        adam_and_soft_update(self.opt, loss, net, self.target, self.eta)


# --- checks -----------------------------------------------------------------------------------
def ours(name: str, K: int, *overrides: str) -> DQNTrainer:
    return warmed_trainer(compose_cfg(name, f"num_seeds={K}", *overrides))


def check_fused_path(name: str, tr: DQNTrainer, steps: int = 30) -> bool:
    """``Trainer.step`` takes the fused path on every update, never a reference one."""
    K = tr.K
    ws = tr._step_inputs().workspace
    ok = True
    shape = dict(with_pde=tr.with_pde, nc=ws.nc, w=ws.w, tanh=ws._tanh)
    if not (tr.with_pde and ws.nc == tr.nP and ws.w == tr.system.noise_dim):
        loud(f"{name} K={K}: the workspace is not the full PDE one: {shape}")
        ok = False
    c0 = dict(SENT.calls)
    u0 = tr.updates.clone()
    install_hot()
    try:
        for _ in range(steps):
            tr.step(10**9)
    finally:
        SENT.unwrap_hot()
    d = {k: SENT.calls[k] - c0[k] for k in SENT.calls}
    n_upd = tr.updates - u0  # per member
    out(f"{name}_K{K}_fused_calls_in_{steps}_steps", d["fused"])
    if d["fused"] != steps or d["ws_backward"] != steps or bool((n_upd != steps).any()):
        loud(f"{name} K={K}: {steps} steps made {n_upd.tolist()} updates per member, "
             f"{d['fused']} fused calls, "
             f"{d['ws_backward']} hand-written backward passes (expected {steps} each)")
        ok = False
    bad = {k: d[k] for k in SENT.REFERENCE if d[k]}
    if bad:
        loud(f"{name} K={K}: SLOW PATH: Trainer.step called the reference {bad}")
        ok = False
    return ok



def _naive_grad_layout(net: nn.Module, model) -> torch.Tensor:
    """The naive network's gradients in ``theta``'s layout (per layer ``W [in, out]``, ``b``,
    placed into the aligned layout of ``model``'s flat parameters)."""
    parts = []
    for m in net:
        if isinstance(m, nn.Linear):
            parts += [m.weight.grad.T.reshape(-1), m.bias.grad]
    return model.from_dense(torch.cat(parts)[None])[0]


def _load_naive(net: nn.Module, model: EnsembleMLP, theta: torch.Tensor) -> None:
    lin = [m for m in net if isinstance(m, nn.Linear)]
    with torch.no_grad():
        for m, (W, b) in zip(lin, model.layers(theta), strict=True):
            m.weight.copy_(W[0].T)
            m.bias.copy_(b[0, 0])


def check_agreement(name: str, tr: DQNTrainer, naive: Naive) -> bool:
    """Fused == autograd reference == naive (terms and gradients) on one batch."""
    s = tr.system
    settings = tr.settings
    A, w = s.num_actions, s.noise_dim
    hidden, act = list(settings.hidden), settings.activation
    g = torch.Generator().manual_seed(12345)
    nD, nP, nB = tr.nD, tr.nP, tr.nB
    # one batch: S_D from the naive replay memory (real transitions), S_P, S_B from the samplers
    idx = torch.randint(0, naive.mem.size, (nD,), generator=g)
    s_D, a_D = naive.mem.buf["s"][idx].double(), naive.mem.buf["a"][idx]
    r_D, s2_D, done_D = naive.mem.buf["r"][idx].double(), naive.mem.buf["s2"][idx].double(), \
        naive.mem.buf["done"][idx]
    u = lambda *sh: torch.rand(*sh, generator=g, dtype=torch.float64)  # noqa: E731
    s_P = problem.pde_points(s, tr.tau, u(nP, 1 + s.state_dim))
    s_B, t_B = problem.boundary_points(s, tr.tau, u(nB, 2 + s.state_dim), tr.boundary_eps,
                                       tr.boundary_lateral)
    all_B = tr.boundary_all
    results = {}
    a_P = a_B = y64 = None  # greedy actions and TD targets in float64, shared by both dtypes
    for dtype in (torch.float64, torch.float32):
        model = EnsembleMLP(tr.in_dim, hidden, A, act, [torch.Generator().manual_seed(0)],
                            dtype=dtype)
        with torch.no_grad():
            model.theta.copy_(tr.theta.detach()[:1].to(dtype))
        th, th_hat = model.theta.detach(), tr.theta_hat[:1].to(dtype)
        b = {k: v.to(dtype)[None] for k, v in (("s_D", s_D), ("s_P", s_P), ("s_B", s_B),
                                               ("t_B", t_B), ("r", r_D), ("s2", s2_D))}
        if y64 is None:
            with torch.no_grad():
                y64 = losses_mod.td_target(model(b["s2"], th_hat), b["r"], done_D[None])
                a_P = model(b["s_P"]).argmax(-1)
                a_B = None if all_B else model(b["s_B"]).argmax(-1)
        y_D = y64.to(dtype)
        # ours: the fused function on a fresh workspace, as the trainer calls it
        ws = JetWorkspace(model, nB, nP, nD, w, True)
        ws.s_BP.copy_(torch.cat((b["s_B"], b["s_P"]), dim=1))
        ws.s_env.zero_()
        q_g = ws.greedy(th)
        terms, grad = ORIG_FUSED(ws, s, th, q_g[:, :nB], s_D=b["s_D"], a_D=a_D[None],
                                      y_D=y_D, s_P=b["s_P"], a_P=a_P, a_B=a_B,
                                      target_B=b["t_B"], lam=tr.lam, mu=tr.mu)
        results[dtype] = (terms[0, :3].clone(), grad[0].clone())
        if dtype is torch.float32:
            break
        # the autograd reference (reference_loss_terms on EnsembleMLP.reference_jet)
        with SENT.off():
            t = ORIG_LOSS_TERMS(model, s, s_D=b["s_D"], a_D=a_D[None], y_D=y_D, s_P=b["s_P"],
                                     a_P=a_P, s_B=b["s_B"], a_B=a_B, target_B=b["t_B"])
        total = t["data"] + tr.lam * t["pde"] + tr.mu * t["boundary"]
        (g_ref,) = torch.autograd.grad(total.sum(), model.theta)
        ref = (torch.stack([t[k][0] for k in ("data", "pde", "boundary")]).detach(), g_ref[0])
        # the naive update's loss with the same weights
        nets = {"hvp": copy.deepcopy(naive.net).double()}
        if s.sigma_diag is not None:
            nets["per_entry"] = copy.deepcopy(naive.net).double()
        for key, net in nets.items():
            _load_naive(net, model, th)
            tD, tP, tB = naive.terms(net, b["s_D"][0], a_D, y_D[0], b["s_P"][0], a_P[0],
                                     b["s_B"][0], b["t_B"][0], None if a_B is None else a_B[0],
                                     per_entry=key == "per_entry")
            net.zero_grad()
            (tD + tr.lam * tP + tr.mu * tB).backward()
            results[f"naive_{key}"] = (torch.stack((tD, tP, tB)).detach(),
                                       _naive_grad_layout(net, model))
        results["ref"] = ref
    ref_t, ref_g = results["ref"]
    out(f"{name}_check_terms_data_pde_boundary",
        " ".join(f"{v:.6g}" for v in ref_t.tolist()))
    ok = True
    if not float(ref_t[1]) > 0:
        loud(f"{name}: the PDE term of the check batch is {float(ref_t[1])}: not exercised")
        ok = False
    for key, tol_t, tol_g in (("fused64", 1e-10, 1e-9), ("naive_hvp", 1e-10, 1e-9),
                              ("naive_per_entry", 1e-10, 1e-9), ("fused32", 1e-4, 1e-3)):
        res = results.get({"fused64": torch.float64, "fused32": torch.float32}.get(key, key))
        if res is None:
            continue
        tt, gg = res
        e_t = max(rel(tt[i].double().reshape(1), ref_t[i].reshape(1)) for i in range(3))
        e_g = rel(gg.double(), ref_g)
        out(f"{name}_check_{key}_vs_autograd_rel_err_terms", e_t)
        out(f"{name}_check_{key}_vs_autograd_rel_err_grad", e_g)
        if not (e_t <= tol_t and e_g <= tol_g):
            loud(f"{name}: {key} DISAGREES with the autograd reference: relative error "
                 f"{e_t:.3g} (terms, tol {tol_t:g}), {e_g:.3g} (gradient, tol {tol_g:g})")
            ok = False
    return ok


def main() -> None:
    ap = system_parser(__doc__, SYSTEMS)
    ap.add_argument("--normalize", action="store_true",
                    help="also time K=8 with network.normalize_inputs=true (the folded input "
                         "map), interleaved with the rest")
    opt, names = parse_systems(ap)
    t_start = time.perf_counter()
    reps = 5 if opt.quick else 9
    n_steps = {"naive": 40, "ours_K1": 80, "ours_K8": 40} if opt.quick else \
        {"naive": 100, "ours_K1": 200, "ours_K8": 100}
    preamble(SIZES, reps, n_steps)
    SENT.install_reference()

    contenders, steps, dims, status = {}, {}, {}, {}
    for name in names:
        cfg = compose_cfg(name)
        naive = Naive(cfg)
        dims[name] = warm_naive(name, naive, cfg, "actions", naive.system.num_actions)
        trainers = {K: ours(name, K) for K in (1, 8)}
        ok = all([check_fused_path(name, trainers[K]) for K in (1, 8)])
        ok = check_agreement(name, trainers[1], naive) and ok
        status[name] = "ok" if ok else "PROBLEM"
        contenders[f"{name}/naive"] = naive.step
        for K, tr in trainers.items():
            contenders[f"{name}/ours_K{K}"] = (lambda t=tr: t.step(10**9))
        if opt.normalize:
            tr_map = ours(name, 8, "network.normalize_inputs=true")
            ok = check_fused_path(name, tr_map) and ok
            status[name] = "ok" if ok else "PROBLEM"
            contenders[f"{name}/ours_K8_mapped"] = (lambda t=tr_map: t.step(10**9))
            steps[f"{name}/ours_K8_mapped"] = n_steps["ours_K8"]
        for k in n_steps:
            steps[f"{name}/{k}"] = n_steps[k]
    t, med = time_contenders(contenders, steps, reps, SENT)
    rows = []
    for name in names:
        nv, k1, k8 = naive_vs_ours(name, t, med)
        if opt.normalize:
            km = med[f"{name}/ours_K8_mapped"]
            out(f"{name}_ours_K8_mapped_ms_per_step", 1e3 * km)
            out(f"{name}_ratio_mapped_over_plain_K8", km / med[f"{name}/ours_K8"])
        rows.append(table_row(name, dims[name], nv, k1, k8, status[name]))
    out("reference_calls_by_training", SENT.reference_calls())
    out("bench_total_s", time.perf_counter() - t_start)
    print()
    print(f"ms per update per seed, medians of {reps} interleaved blocks, "
          f"{torch.get_num_threads()} thread(s), torch {torch.__version__}; ratio = naive / ours")
    print()
    print("| system | state/noise/action dims | naive ms per update | ours K=1 ms (ratio) | "
          "ours K=8 ms per seed (ratio) | fused path and agreement |")
    print("|---|---|---|---|---|---|")
    print("\n".join(rows))
    exit_on_problems()


if __name__ == "__main__":
    main()
