"""Benchmark of the training update (issue 4): naive baseline vs ours, K = 1, 8, 32, a real run.

    .venv/bin/python benchmarks/bench_update.py [--quick] [--threads N] [--compile] [--pde P]

Prints ``name = value`` lines. Everything is timed in one process; the step timings are
*interleaved* (round-robin blocks of steps, repeated) so that load from other processes hits all
contenders alike, and each is reported as the median and the minimum over its blocks. Ratios use
the medians.

- ``naive``: the update written the straightforward way, one environment step plus one gradient
  step: one ``torch.nn.Sequential`` (3 -> 32 -> 32 -> 32 -> 5, tanh), ``torch.optim.Adam``, the
  PDE residual by autograd double backward with one ``autograd.grad`` call per Hessian-diagonal
  entry (valid for the paper's diagonal sigma), 64/64/64 points, 5 actions.
- ``ours_K{1,8,32}``: ``Trainer.step`` of ``pirl_cli.jobs.train`` (environment step + update for K
  members at once), the same sizes.
- ``train_K8``: ``pirl_cli.jobs.train.train`` end to end (Trainer construction, checkpoint and
  metrics writing included) with ``num_seeds=8`` for E and 2E episodes (cost linear in episodes).
- ``mc_*``: ``pirl_cli.truth.montecarlo.safety_probability`` of the nominal controller, 10^4 starts
  (the paper's 100 x 100 grid) x 100 paths x 20 steps.
- ``dp_*``: ``pirl_cli.truth.dp.solve(system, 20)``, the exact reference.
- ``--compile``: also times ``torch.compile`` of a buffer-free version of our update (the
  experiment behind not shipping a compile option: see the printed ``compile_*`` lines).
"""

from __future__ import annotations

import argparse
import copy
import math
import statistics
import tempfile
import time

import torch
from harness import NaiveMemory, adam_and_soft_update, interleaved, out
from harness import compose_cfg as _compose
from torch import Tensor, nn

from pirl_cli.config import validate_train
from pirl_cli.jobs.train import build_trainer, train
from pirl_cli.learn import problem
from pirl_cli.learn.dqn import DQNTrainer
from pirl_cli.learn.model import EnsembleMLP

# The paper's sizes (64 data / 64 PDE / 64 boundary points), so that the numbers stay comparable
# across default changes; the tuned default uses 128 PDE points (--pde 128 measures it).
SIZES = ["algorithm.batch_data=64", "algorithm.batch_pde=64", "algorithm.batch_boundary=64"]


def compose_cfg(*overrides: str):
    return _compose(*SIZES, *overrides)


# --- (a) the naive baseline ---------------------------------------------------------------
class Naive:
    """One run, written the straightforward way (see the module docstring)."""

    def __init__(self, cfg, seed: int = 0):
        d = validate_train(cfg)
        self.system = s = d["system"]
        a = cfg.algorithm
        self.lam, self.mu, self.tau, self.N_D = d["lam"], float(cfg.mu), float(cfg.tau), \
            d["n_tau_D"]
        self.eta, self.eps, self.eps_decay, self.eps_min = a.eta, a.eps_start, a.eps_decay, \
            a.eps_min
        self.nD, self.nP, self.nB = a.batch_data, a.batch_pde, a.batch_boundary
        self.gen = torch.Generator().manual_seed(seed)
        torch.manual_seed(seed)
        self.net = nn.Sequential(nn.Linear(3, 32), nn.Tanh(), nn.Linear(32, 32), nn.Tanh(),
                                 nn.Linear(32, 32), nn.Tanh(), nn.Linear(32, s.num_actions))
        self.target = copy.deepcopy(self.net)
        self.opt = torch.optim.Adam(self.net.parameters(), lr=a.lr)
        self.mem = NaiveMemory(int(a.replay_capacity), 3, torch.float32)
        self.actions = s.actions.float()
        self.n, self.x = None, None

    def _u(self, *shape):
        return torch.rand(*shape, generator=self.gen)

    def step(self) -> None:
        s = self.system
        if self.n is None:
            self.n, self.x = self.N_D, s.omega_D.from_unit(self._u(2))
        s_cur = torch.cat((torch.tensor([self.n * s.dt]), self.x))
        with torch.no_grad():
            a_greedy = int(self.net(s_cur).argmax())
        a = int(self._u(1) * s.num_actions) if float(self._u(1)) < self.eps else a_greedy
        xi = torch.randn(2, generator=self.gen)
        x2 = s.step_euler(self.x, self.actions[a], xi)
        done = self.n == 0 or not bool(s.is_safe(x2))
        r = 1.0 if self.n == 0 else 0.0
        s_next = torch.cat((torch.tensor([(self.n - 1) * s.dt]), x2))
        self.mem.push(s_cur, a, r, s_next, done)
        self.n, self.x = (None, None) if done else (self.n - 1, x2)
        self.eps = max(self.eps_min, self.eps * (1 - self.eps_decay))
        self.update()

    def update(self) -> None:
        s, net = self.system, self.net
        idx = torch.randint(0, self.mem.size, (self.nD,), generator=self.gen)
        b = {k: v[idx] for k, v in self.mem.buf.items()}
        with torch.no_grad():
            y = b["r"] + (~b["done"]).float() * self.target(b["s2"]).max(-1).values
        q_D = net(b["s"]).gather(1, b["a"][:, None]).squeeze(1)
        loss_D = ((q_D - y) ** 2).mean()
        # PDE residual: autograd double backward, one call per Hessian-diagonal entry
        s_P = problem.pde_points(s, self.tau, self._u(self.nP, 3))
        with torch.no_grad():
            a_P = net(s_P).argmax(-1)
        s_P.requires_grad_(True)
        q = net(s_P).gather(1, a_P[:, None]).squeeze(1)
        (g,) = torch.autograd.grad(q.sum(), s_P, create_graph=True)
        x, u = s_P[:, 1:].detach(), self.actions[a_P]
        sig2 = torch.diagonal(s.diffusion(x, u), dim1=-2, dim2=-1) ** 2  # diagonal sigma
        trace = 0.0
        for i in range(1, 3):
            (h,) = torch.autograd.grad(g[:, i].sum(), s_P, create_graph=True)
            trace = trace + sig2[:, i - 1] * h[:, i]
        w_p = -g[:, 0] + (g[:, 1:] * s.drift(x, u)).sum(-1) + 0.5 * trace
        loss_P = (w_p**2).mean()
        s_B, t_B = problem.boundary_points(s, self.tau, self._u(self.nB, 4))
        with torch.no_grad():
            a_B = net(s_B).argmax(-1)
        q_B = net(s_B).gather(1, a_B[:, None]).squeeze(1)
        loss_B = ((q_B - t_B) ** 2).mean()
        loss = loss_D + self.lam * loss_P + self.mu * loss_B
        adam_and_soft_update(self.opt, loss, net, self.target, self.eta)


# --- ours ------------------------------------------------------------------------------------
def ours(K: int) -> DQNTrainer:
    cfg = compose_cfg(f"num_seeds={K}")
    tr = build_trainer(cfg)
    for _ in range(int(cfg.algorithm.learning_starts) + 20):  # every later step updates
        tr.step(10**9)
    return tr


def real_run(episodes: int, K: int = 8) -> dict:
    cfg = compose_cfg(f"num_seeds={K}", f"episodes={episodes}", "progress=false",
                      f"checkpoint_every={episodes}")
    with tempfile.TemporaryDirectory() as d:
        return train(cfg, d)


# --- the compile experiment -------------------------------------------------------------------
def functional_update(model: EnsembleMLP, theta: Tensor, s_B, s_P, s_D, v, dirs_t, a_B, a_P,
                      a_D, y_D, target_B, lam: float, mu: float):
    """Our update without buffers or in-place ops (what ``torch.compile`` can take): the same
    forward-mode jet with the combined row ``c = t_v + S/2`` and the same reverse pass as
    :class:`pirl_cli.learn.workspace.JetWorkspace`. Returns ``(terms [K, 4], grad [K, P])``."""
    act = model.act
    K, nB, nP, nD = s_B.shape[0], s_B.shape[1], s_P.shape[1], s_D.shape[1]
    w = dirs_t.shape[1]
    layers = model.layers(theta)
    L = len(layers)
    ap = torch.cat((s_B, s_P, s_D), dim=1)
    atc = torch.cat((dirs_t.reshape(K, w * nP, -1), v), dim=1)
    saved = []
    for i, (W, b) in enumerate(layers):
        zp, ztc = torch.baddbmm(b, ap, W), torch.bmm(atc, W)
        if i == L - 1:
            break
        h = W.shape[-1]
        y = act.phi(zp)
        d1 = act.d1(zp, y)
        zc, yc, d1c = zp[:, nB:nB + nP], y[:, nB:nB + nP], d1[:, nB:nB + nP]
        d2c = act.d2(zc, yc, d1c)
        z4 = ztc.view(K, w + 1, nP, h)
        ssq = (z4[:, :w] * z4[:, :w]).sum(dim=1)
        y4 = d1c.unsqueeze(1) * z4
        h3 = 0.5 * act.d3(zc, yc, d1c, d2c) * ssq
        saved.append((ap, atc, d1, d2c, z4, h3))
        ap = y
        atc = torch.cat((y4[:, :w].reshape(K, w * nP, h), y4[:, w] + 0.5 * d2c * ssq), dim=1)
    saved.append((ap, atc, None, None, None, None))
    rD = zp[:, nB + nP:].gather(-1, a_D.unsqueeze(-1)).squeeze(-1) - y_D
    rB = zp[:, :nB].gather(-1, a_B.unsqueeze(-1)).squeeze(-1) - target_B
    rP = ztc[:, w * nP:].gather(-1, a_P.unsqueeze(-1)).squeeze(-1)
    data, pde, bound = (rD * rD).mean(-1), (rP * rP).mean(-1), (rB * rB).mean(-1)
    terms = torch.stack((data, pde, bound, data + lam * pde + mu * bound), dim=-1)
    A = zp.shape[-1]

    def hot(a, g):
        return nn.functional.one_hot(a, A).to(g.dtype) * g.unsqueeze(-1)

    zeros = torch.zeros(K, nP, A, dtype=zp.dtype)
    g_p = torch.cat((hot(a_B, rB * (2 * mu / nB)), zeros, hot(a_D, rD * (2 / nD))), dim=1)
    g_tc = torch.cat((torch.zeros(K, w * nP, A, dtype=zp.dtype), hot(a_P, rP * (2 * lam / nP))),
                     dim=1)
    grads: list[Tensor] = []
    g_ap = g_atc = None
    for i in range(L - 1, -1, -1):
        W, _ = layers[i]
        ap, atc, d1, d2c, z4, h3 = saved[i]
        if i < L - 1:
            h = W.shape[-1]
            g4 = g_atc.view(K, w + 1, nP, h)
            g_yc, d1c = g4[:, w], d1[:, nB:nB + nP]
            gt = d1c.unsqueeze(1) * g4[:, :w] + (d2c * g_yc).unsqueeze(1) * z4[:, :w]
            g_tc = torch.cat((gt.reshape(K, w * nP, h), d1c * g_yc), dim=1)
            g_d1 = (z4 * g4).sum(dim=1)
            g_p = d1 * g_ap
            g_p = torch.cat((g_p[:, :nB], g_p[:, nB:nB + nP] + d2c * g_d1 + h3 * g_yc,
                             g_p[:, nB + nP:]), dim=1)
        gW = torch.bmm(ap.transpose(1, 2), g_p) + torch.bmm(atc.transpose(1, 2), g_tc)
        grads = [gW.reshape(K, -1), g_p.sum(dim=1), *grads]
        if i > 0:
            WT = W.transpose(1, 2)
            g_ap, g_atc = torch.bmm(g_p, WT), torch.bmm(g_tc, WT)
    return terms, torch.cat(grads, dim=1)


def compile_experiment(K: int = 8, reps: int = 5, n: int = 50) -> None:
    from pirl_cli.learn.losses import augmented_directions, fused_terms_and_grad

    tr = ours(K)
    inputs = tr._step_inputs()
    ws, th, system = inputs.workspace, inputs.theta, tr.system
    nB, nP, nD = tr.nB, tr.nP, tr.nD
    g = torch.Generator().manual_seed(0)
    s_B, s_P, s_D = (torch.rand(K, m, 3, generator=g) for m in (nB, nP, nD))
    a_B, a_P, a_D = (torch.randint(0, tr.A, (K, m), generator=g) for m in (nB, nP, nD))
    y_D, t_B = torch.rand(K, nD, generator=g), torch.rand(K, nB, generator=g)
    v, dirs = augmented_directions(system, s_P, tr.actions[a_P])
    dirs_t = dirs.transpose(1, 2).contiguous()
    args = (tr.model, th, s_B, s_P, s_D, v, dirs_t, a_B, a_P, a_D, y_D, t_B, tr.lam, tr.mu)
    t0 = time.perf_counter()
    try:
        compiled = torch.compile(functional_update, dynamic=False, fullgraph=True)
        with torch.no_grad():
            got = compiled(*args)
    except Exception as exc:  # no compiler, unsupported platform, ...
        out("compile_error", repr(str(exc).splitlines()[0] if str(exc) else exc))
        return
    out("compile_warmup_s", time.perf_counter() - t0)
    ref = functional_update(*args)
    out("compile_max_abs_grad_diff", float((got[1] - ref[1]).abs().max()))

    def eager_ws():
        ws.s_BP.copy_(torch.cat((s_B, s_P), dim=1))
        q = ws.greedy(th)
        fused_terms_and_grad(ws, system, th, q[:, :nB], s_D=s_D, a_D=a_D, y_D=y_D, s_P=s_P,
                             a_P=a_P, a_B=a_B, target_B=t_B, lam=tr.lam, mu=tr.mu)

    with torch.no_grad():
        t = interleaved({"eager": eager_ws, "compiled": lambda: compiled(*args),
                         "functional_eager": lambda: functional_update(*args)},
                        {"eager": n, "compiled": n, "functional_eager": n}, reps)
    for k, v_ in t.items():
        out(f"compile_K{K}_{k}_ms_per_update", 1e3 * statistics.median(v_))


# --- main -----------------------------------------------------------------------------------------
def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="a short run (< 2 minutes)")
    ap.add_argument("--threads", type=int, default=1, help="torch intra-op threads")
    ap.add_argument("--compile", action="store_true", help="also time torch.compile")
    ap.add_argument("--skip-mc-dp", action="store_true", help="skip Monte Carlo and DP")
    ap.add_argument("--pde", type=int, default=64,
                    help="PDE collocation points per step (64: the paper's; the default pirl: 128)")
    opt = ap.parse_args()
    SIZES[1] = f"algorithm.batch_pde={opt.pde}"
    print(f"sizes = {' '.join(SIZES)}")
    torch.set_num_threads(opt.threads)
    t_start = time.perf_counter()
    out("threads", torch.get_num_threads())
    out("torch", torch.__version__)
    reps = 5 if opt.quick else 9
    n = {"naive": 40, "ours_K1": 80, "ours_K8": 40, "ours_K32": 12} if opt.quick else \
        {"naive": 100, "ours_K1": 200, "ours_K8": 100, "ours_K32": 30}

    naive = Naive(compose_cfg())
    for _ in range(80):  # fill the replay memory a little
        naive.step()
    trainers = {K: ours(K) for K in (1, 8, 32)}
    contenders = {"naive": naive.step, **{f"ours_K{K}": (lambda t=t: t.step(10**9))
                                          for K, t in trainers.items()}}
    t = interleaved(contenders, n, reps)
    med = {k: statistics.median(v) for k, v in t.items()}
    Ks = {"naive": 1, "ours_K1": 1, "ours_K8": 8, "ours_K32": 32}
    for k in contenders:
        out(f"{k}_ms_per_update", 1e3 * med[k])
        out(f"{k}_ms_per_update_min", 1e3 * min(t[k]))
        out(f"{k}_ms_per_update_per_seed", 1e3 * med[k] / Ks[k])
    for K in (1, 8, 32):
        out(f"ratio_naive_over_ours_K{K}_per_seed", med["naive"] / (med[f"ours_K{K}"] / K))
    # linear in K: cost(K) = a + b K; the slope b from K = 8 -> 32
    slope = (med["ours_K32"] - med["ours_K8"]) / 24
    out("ours_ms_per_added_seed_K8_to_K32", 1e3 * slope)
    out("ours_ms_fixed_per_step_fit", 1e3 * (med["ours_K8"] - 8 * slope))

    # (d) real runs, startup included; E and 2E episodes (linear in episodes)
    E = 100 if opt.quick else 400
    runs = {}
    for e in (E, 2 * E):
        r = real_run(e)
        runs[e] = r
        per_seed = r["wall_s"] * 1e3 / r["updates"]
        out(f"train_K8_E{e}_wall_s", r["wall_s"])
        out(f"train_K8_E{e}_updates", r["updates"])
        out(f"train_K8_E{e}_steps", r["steps"])
        out(f"train_K8_E{e}_ms_per_update_per_seed", per_seed)
        out(f"ratio_naive_over_train_K8_E{e}_per_seed", 1e3 * med["naive"] / per_seed)
    out("train_K8_wall_ratio_2E_over_E", runs[2 * E]["wall_s"] / runs[E]["wall_s"])
    out("train_K8_updates_ratio_2E_over_E", runs[2 * E]["updates"] / runs[E]["updates"])

    if not opt.skip_mc_dp:
        system = trainers[1].system
        try:
            from pirl_cli.truth.montecarlo import nominal_policy, safety_probability
        except ImportError as exc:
            out("mc_skipped", repr(str(exc)))
        else:
            starts = system.eval_set("paper100").starts
            g = torch.Generator().manual_seed(0)
            t0 = time.perf_counter()
            p, _ = safety_probability(system, nominal_policy(system), starts, 20, 100,
                                      generator=g)
            dt = time.perf_counter() - t0
            out("mc_starts_x_paths_x_steps", f"{starts.shape[0]} x 100 x 20")
            out("mc_seconds", dt)
            out("mc_path_steps_per_second", starts.shape[0] * 100 * 20 / dt)
            out("mc_mean_p", float(p.mean()))
        try:
            from pirl_cli.truth import dp
        except ImportError as exc:
            out("dp_skipped", repr(str(exc)))
        else:
            t0 = time.perf_counter()
            sol = dp.solve(system, 20)
            out("dp_solve_N20_seconds", time.perf_counter() - t0)
            out("dp_grid", "x".join(str(len(a)) for a in getattr(sol, "axes", [])) or "?")

    if opt.compile:
        compile_experiment()
    out("bench_total_s", time.perf_counter() - t_start)
    if math.isnan(med["naive"]):
        raise SystemExit(1)


if __name__ == "__main__":
    main()
