"""The capacity floor of a critic (docs/systems/ABLATION.md): an MLP ``[h, x] -> V_n(x)`` fitted
to a system's DP by plain regression, scored as ``pirl evaluate`` scores a critic (its critic
set at ``h = tau``, the states in C minus T).

    .venv/bin/python docs/systems/fit_dp.py planar 32,32,32 30000 [TAU]

It answers one question: can a network of this size represent the value well enough? If this
fit scores far below a learned critic, the critic's error comes from its learning signal.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import torch
from omegaconf import OmegaConf

from pirl_cli.jobs.montecarlo import exact_solution
from pirl_cli.systems.build import build_system

CONF = Path(__file__).resolve().parents[2] / "conf" / "system"
STATES_PER_STEP = 20000
BATCH = 512


def main(name: str, hidden: list[int], steps: int, tau: float) -> None:
    torch.set_num_threads(1)
    system = build_system(OmegaConf.load(CONF / f"{name}.yaml"))
    n_tau = round(tau / system.dt)
    sol = exact_solution(system, n_tau)  # the DP cache of pirl (outputs/.cache/dp)
    g = torch.Generator().manual_seed(0)
    inputs, targets = [], []
    for n in range(n_tau + 1):  # states of C minus T, where the critic's value is defined
        u = torch.rand(STATES_PER_STEP, system.state_dim, generator=g, dtype=torch.float64)
        x = system.omega_P.from_unit(u)
        x = x[system.is_safe(x) & ~system.in_target(x)]
        h = torch.full((x.shape[0], 1), n * system.dt, dtype=torch.float64)
        inputs.append(torch.cat((h, x), 1))
        targets.append(sol.value(n, x, lookahead=False))
    X, Y = torch.cat(inputs).float(), torch.cat(targets).float()
    layers: list[torch.nn.Module] = []
    d = X.shape[1]
    for width in hidden:
        layers += [torch.nn.Linear(d, width), torch.nn.Tanh()]
        d = width
    net = torch.nn.Sequential(*layers, torch.nn.Linear(d, 1))
    opt = torch.optim.Adam(net.parameters(), lr=1e-3)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, steps, eta_min=1e-5)
    cs = system.eval_set(system.eval_names()[0])
    scored = system.is_safe(cs.starts) & ~system.in_target(cs.starts)
    exact = sol.value(n_tau, cs.starts).double()
    s_eval = torch.cat((torch.full((cs.starts.shape[0], 1), tau, dtype=torch.float64),
                        cs.starts), 1).float()
    t0 = time.perf_counter()
    for it in range(steps):
        idx = torch.randint(0, X.shape[0], (BATCH,), generator=g)
        loss = ((net(X[idx])[:, 0] - Y[idx]) ** 2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
        if (it + 1) % max(1, steps // 5) == 0:
            with torch.no_grad():
                err = (net(s_eval)[:, 0].double() - exact)[scored]
            print(f"step {it + 1}: train loss {float(loss.detach()):.2e}, critic-set MSE "
                  f"{float((err ** 2).mean()):.2e} ({time.perf_counter() - t0:.0f} s)",
                  flush=True)


if __name__ == "__main__":
    main(sys.argv[1], [int(v) for v in sys.argv[2].split(",")], int(sys.argv[3]),
         float(sys.argv[4]) if len(sys.argv) > 4 else 2.0)
