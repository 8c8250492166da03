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

import argparse
import contextlib
import copy
import statistics
import sys
import time
from pathlib import Path

import torch
from hydra import compose, initialize_config_module
from torch import nn

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import pirl_cli.learn.dqn as dqn_mod  # noqa: E402
import pirl_cli.learn.losses as losses_mod  # noqa: E402
from pirl_cli.config import validate_train  # noqa: E402
from pirl_cli.jobs.train import build_trainer  # noqa: E402
from pirl_cli.learn import problem  # noqa: E402
from pirl_cli.learn.dqn import DQNTrainer  # noqa: E402
from pirl_cli.learn.model import ACTIVATIONS, EnsembleMLP  # noqa: E402
from pirl_cli.learn.workspace import JetWorkspace  # noqa: E402

SYSTEMS = ["beard", "interval", "reach1d", "pendulum", "dubins", "dubins_reach", "cartpole"]
# the tuned default's sizes (64 data / 128 PDE / 64 boundary), spelled out
SIZES = ["algorithm=pirl", "algorithm.batch_data=64", "algorithm.batch_pde=128",
         "algorithm.batch_boundary=64"]
PROBLEMS: list[str] = []  # every loud message, for the summary and the exit status


def out(name: str, value) -> None:
    if isinstance(value, float):
        value = f"{value:.4g}"
    print(f"{name} = {value}", flush=True)


def loud(msg: str) -> None:
    PROBLEMS.append(msg)
    print(f"!!! {msg}", flush=True)


def compose_cfg(system: str, *overrides: str):
    with initialize_config_module("pirl_cli.conf", version_base="1.3"):
        return compose("config", overrides=[f"system={system}", *SIZES, *overrides])


# --- sentinels: training must take the fused path -------------------------------------------
class Sentinels:
    """Counting call-through wrappers: ``fused`` on the hot path (``pirl_cli.learn.dqn``'s name),
    ``JetWorkspace.backward``; and the reference implementations that training must never call.
    """

    REFERENCE = ("reference_loss_terms", "reference_pde_residual", "EnsembleMLP.reference_jet")

    def __init__(self):
        self.calls = {k: 0 for k in (*self.REFERENCE, "fused", "ws_backward")}
        self.counting = True
        self.orig_loss_terms = losses_mod.reference_loss_terms
        self.orig_pde_residual = losses_mod.reference_pde_residual
        self.orig_jet = EnsembleMLP.reference_jet
        self.orig_fused = dqn_mod.fused_terms_and_grad
        self.orig_backward = JetWorkspace.backward

    def _wrap(self, key, fn):
        def wrapper(*args, **kwargs):
            if self.counting:
                self.calls[key] += 1
            return fn(*args, **kwargs)
        return wrapper

    @contextlib.contextmanager
    def off(self):
        """Calls of the benchmark's own checks (which use the references) are not counted."""
        self.counting = False
        try:
            yield
        finally:
            self.counting = True

    def install_reference(self) -> None:
        """Sentinels on the reference implementations, in every pirl_cli module holding them."""
        for key, orig in (("reference_loss_terms", self.orig_loss_terms),
                          ("reference_pde_residual", self.orig_pde_residual)):
            w = self._wrap(key, orig)
            for mod in [m for n, m in sys.modules.items() if n.startswith("pirl_cli")]:
                if getattr(mod, key, None) is orig:
                    setattr(mod, key, w)
        EnsembleMLP.reference_jet = self._wrap("EnsembleMLP.reference_jet", self.orig_jet)

    def install_hot(self) -> None:
        dqn_mod.fused_terms_and_grad = self._wrap("fused", self.orig_fused)
        JetWorkspace.backward = self._wrap("ws_backward", self.orig_backward)

    def remove_hot(self) -> None:  # for the timing: not even a wrapper's cost on our side
        dqn_mod.fused_terms_and_grad = self.orig_fused
        JetWorkspace.backward = self.orig_backward

    def reference_calls(self) -> int:
        return sum(self.calls[k] for k in self.REFERENCE)


SENT = Sentinels()


# --- the naive baseline -----------------------------------------------------------------------
class _Fn(nn.Module):
    def __init__(self, fn):
        super().__init__()
        self.fn = fn

    def forward(self, x):
        return self.fn(x)


def _activation(name: str) -> nn.Module:
    return nn.Tanh() if name == "tanh" else _Fn(ACTIVATIONS[name].phi)


class Naive:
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
                layers.append(_activation(cfg.network.activation))
        self.net = nn.Sequential(*layers)
        self.target = copy.deepcopy(self.net)
        self.opt = torch.optim.Adam(self.net.parameters(), lr=a.lr)
        cap = int(a.replay_capacity)
        self.buf = {"s": torch.zeros(cap, d_in, dtype=dtype),
                    "a": torch.zeros(cap, dtype=torch.long),
                    "r": torch.zeros(cap, dtype=dtype), "s2": torch.zeros(cap, d_in, dtype=dtype),
                    "done": torch.zeros(cap, dtype=torch.bool)}
        self.cap, self.size, self.ptr = cap, 0, 0
        self.actions = s.actions.to(dtype)
        self.n, self.x, self.start = None, None, None

    def _u(self, *shape):
        return torch.rand(*shape, generator=self.gen, dtype=self.dtype)

    def step(self) -> None:
        s = self.system
        if self.n is None:  # reset; a start already absorbing is one terminal transition
            self.n, self.x = self.N_D, s.omega_D.from_unit(self._u(self.n_x))
            self.start = problem.start_status(s, self.x)
        s_cur = torch.cat((torch.tensor([self.n * s.dt], dtype=self.dtype), self.x))
        with torch.no_grad():
            a_greedy = int(self.net(s_cur).argmax())
        a = int(self._u(1) * s.num_actions) if float(self._u(1)) < self.eps else a_greedy
        xi = torch.randn(self.w, generator=self.gen, dtype=self.dtype)
        success, _, x2, done = problem.transition(s, torch.tensor(self.n), self.x,
                                                  self.actions[a], xi, start=self.start)
        done = bool(done)
        s_next = torch.cat((torch.tensor([(self.n - 1) * s.dt], dtype=self.dtype), x2))
        i = self.ptr
        self.buf["s"][i], self.buf["a"][i], self.buf["r"][i] = s_cur, a, float(success)
        self.buf["s2"][i], self.buf["done"][i] = s_next, done
        self.ptr, self.size = (i + 1) % self.cap, min(self.size + 1, self.cap)
        self.n, self.x, self.start = (None, None, None) if done else (self.n - 1, x2, None)
        self.eps = max(self.eps_min, self.eps * (1 - self.eps_decay))
        if self.size >= self.learning_starts:
            self.update()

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
        idx = torch.randint(0, self.size, (self.nD,), generator=self.gen)
        b = {k: v[idx] for k, v in self.buf.items()}
        with torch.no_grad():
            y = torch.where(b["done"], b["r"], b["r"] + self.target(b["s2"]).max(-1).values)
        s_P, s_B, t_B = self.sample_PB()
        with torch.no_grad():
            a_P = net(s_P).argmax(-1)
            a_B = None if self.boundary_all else net(s_B).argmax(-1)
        loss_D, loss_P, loss_B = self.terms(net, b["s"], b["a"], y, s_P, a_P, s_B, t_B, a_B)
        loss = loss_D + self.lam * loss_P + self.mu * loss_B
        self.opt.zero_grad()
        loss.backward()
        self.opt.step()
        with torch.no_grad():
            for p, pt in zip(net.parameters(), self.target.parameters(), strict=True):
                pt.lerp_(p, self.eta)


# --- checks -----------------------------------------------------------------------------------
def ours(name: str, K: int, *overrides: str) -> DQNTrainer:
    cfg = compose_cfg(name, f"num_seeds={K}", *overrides)
    tr = build_trainer(cfg)
    for _ in range(int(cfg.algorithm.learning_starts) + 20):  # every later step updates
        tr.step(10**9)
    return tr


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
    SENT.install_hot()
    try:
        for _ in range(steps):
            tr.step(10**9)
    finally:
        SENT.remove_hot()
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


def _rel(a: torch.Tensor, b: torch.Tensor) -> float:
    return float((a - b).abs().max() / b.abs().max().clamp(min=1e-30))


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
    idx = torch.randint(0, naive.size, (nD,), generator=g)
    s_D, a_D = naive.buf["s"][idx].double(), naive.buf["a"][idx]
    r_D, s2_D, done_D = naive.buf["r"][idx].double(), naive.buf["s2"][idx].double(), \
        naive.buf["done"][idx]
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
        terms, grad = SENT.orig_fused(ws, s, th, q_g[:, :nB], s_D=b["s_D"], a_D=a_D[None],
                                      y_D=y_D, s_P=b["s_P"], a_P=a_P, a_B=a_B,
                                      target_B=b["t_B"], lam=tr.lam, mu=tr.mu)
        results[dtype] = (terms[0, :3].clone(), grad[0].clone())
        if dtype is torch.float32:
            break
        # the autograd reference (reference_loss_terms on EnsembleMLP.reference_jet)
        with SENT.off():
            t = SENT.orig_loss_terms(model, s, s_D=b["s_D"], a_D=a_D[None], y_D=y_D, s_P=b["s_P"],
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
        e_t = max(_rel(tt[i].double().reshape(1), ref_t[i].reshape(1)) for i in range(3))
        e_g = _rel(gg.double(), ref_g)
        out(f"{name}_check_{key}_vs_autograd_rel_err_terms", e_t)
        out(f"{name}_check_{key}_vs_autograd_rel_err_grad", e_g)
        if not (e_t <= tol_t and e_g <= tol_g):
            loud(f"{name}: {key} DISAGREES with the autograd reference: relative error "
                 f"{e_t:.3g} (terms, tol {tol_t:g}), {e_g:.3g} (gradient, tol {tol_g:g})")
            ok = False
    return ok


# --- timing -----------------------------------------------------------------------------------
def interleaved(contenders: dict, steps: dict, reps: int) -> dict[str, list[float]]:
    """Seconds per call of each contender, ``reps`` round-robin blocks of ``steps[name]``."""
    times: dict[str, list[float]] = {k: [] for k in contenders}
    for _ in range(reps):
        for name, fn in contenders.items():
            t0 = time.perf_counter()
            for _ in range(steps[name]):
                fn()
            times[name].append((time.perf_counter() - t0) / steps[name])
    return times


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer timing blocks (about a minute)")
    ap.add_argument("--threads", type=int, default=1, help="torch intra-op threads")
    ap.add_argument("--systems", default=",".join(SYSTEMS),
                    help=f"comma-separated systems (default: all: {','.join(SYSTEMS)})")
    ap.add_argument("--normalize", action="store_true",
                    help="also time K=8 with network.normalize_inputs=true (the folded input "
                         "map), interleaved with the rest")
    opt = ap.parse_args()
    names = [n.strip() for n in opt.systems.split(",") if n.strip()]
    torch.set_num_threads(opt.threads)
    t_start = time.perf_counter()
    print(f"sizes = {' '.join(SIZES)}")
    out("threads", torch.get_num_threads())
    out("torch", torch.__version__)
    reps = 5 if opt.quick else 9
    n_steps = {"naive": 40, "ours_K1": 80, "ours_K8": 40} if opt.quick else \
        {"naive": 100, "ours_K1": 200, "ours_K8": 100}
    out("blocks", reps)
    out("steps_per_block", " ".join(f"{k}:{v}" for k, v in n_steps.items()))
    SENT.install_reference()

    contenders, steps, dims, status = {}, {}, {}, {}
    for name in names:
        cfg = compose_cfg(name)
        naive = Naive(cfg)
        for _ in range(int(cfg.algorithm.learning_starts) + 20):  # fill the memory a little
            naive.step()
        s = naive.system
        dims[name] = (s.state_dim, s.noise_dim, s.num_actions)
        out(f"{name}_dims_state_noise_actions", "/".join(map(str, dims[name])))
        out(f"{name}_problem", s.problem)
        out(f"{name}_lam_mu", f"{naive.lam:g} {naive.mu:g}")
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
    calls_before = SENT.reference_calls()
    for fn in contenders.values():  # warm-up (one block's worth of each)
        for _ in range(5):
            fn()
    t = interleaved(contenders, steps, reps)
    if SENT.reference_calls() != calls_before:
        loud(f"SLOW PATH while timing: reference calls {SENT.calls}")
    med = {k: statistics.median(v) for k, v in t.items()}
    Ks = {"naive": 1, "ours_K1": 1, "ours_K8": 8}
    rows = []
    for name in names:
        for k, K in Ks.items():
            key = f"{name}/{k}"
            out(f"{name}_{k}_ms_per_step", 1e3 * med[key])
            out(f"{name}_{k}_ms_per_step_min", 1e3 * min(t[key]))
            out(f"{name}_{k}_ms_per_update_per_seed", 1e3 * med[key] / K)
        nv = med[f"{name}/naive"]
        k1, k8 = med[f"{name}/ours_K1"], med[f"{name}/ours_K8"] / 8
        out(f"{name}_ratio_naive_over_ours_K1", nv / k1)
        out(f"{name}_ratio_naive_over_ours_K8_per_seed", nv / k8)
        if opt.normalize:
            km = med[f"{name}/ours_K8_mapped"]
            out(f"{name}_ours_K8_mapped_ms_per_step", 1e3 * km)
            out(f"{name}_ratio_mapped_over_plain_K8", km / med[f"{name}/ours_K8"])
        rows.append(f"| {name} | {'/'.join(map(str, dims[name]))} | {1e3 * nv:.3g} | "
                    f"{1e3 * k1:.3g} ({nv / k1:.1f}x) | {1e3 * k8:.3g} ({nv / k8:.1f}x) | "
                    f"{status[name]} |")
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
    if PROBLEMS:
        print()
        print(f"!!! {len(PROBLEMS)} PROBLEM(S):")
        for p in PROBLEMS:
            print(f"!!!   {p}")
        raise SystemExit(1)


if __name__ == "__main__":
    main()
