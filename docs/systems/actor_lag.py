"""How far a TD3-PIRL member's actor lags its own critic (docs/systems/ABLATION.md): the Monte
Carlo safety of each member's actor against that of the greedy policy of its critic over the
actor's control and the grid of the box (``target_max = grid``'s default: 11 levels on one
input, 3 x 3 on two), on
the system's policy set, on the same noise streams.

    .venv/bin/python docs/systems/actor_lag.py RUN/checkpoint.h5 [PATHS] [--ensemble]

With ``target_max = grid`` the critics' targets are the value of that greedy policy, not the
actor's: a member whose greedy policy scores well above its actor has an actor stuck below
what its critic knows (``algorithm.actor_greedy`` pulls it there). ``--ensemble`` adds the
ensemble's greedy policy over all members' controls and the grid for the members' mean of
the twins' mean, beside evaluate's default (median) rule. One thread; seconds per policy.
"""

from __future__ import annotations

import sys
import time

import torch

from pirl_cli.config import grid_levels
from pirl_cli.jobs.critic import Critic, _inputs
from pirl_cli.learn.controls import control_grid
from pirl_cli.truth import montecarlo


def _greedy(critic, rows: torch.Tensor, candidates):
    """The policy ``(n_remaining, x) -> u``: the best of ``candidates(s) [B, J, m]`` and the
    grid for the mean over ``rows`` (critic rows: twins of members) of their Q (``--ensemble``:
    every member's control and the grid for all members' twins; a member's own greedy policy
    is pirl's ``td3_policy=greedy``)."""
    box = critic.system.control_box.to(critic.dtype)  # the targets' default grid (about 11)
    grid = control_grid(box[:, 0], box[:, 1], grid_levels(critic.system.control_dim, None))

    def pol(n_rem: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
        h = n_rem.to(critic.dtype) * critic.system.dt
        with torch.no_grad():
            s = _inputs(h, x, critic.dtype)
            B = s.shape[0]
            cand = torch.cat((candidates(h, x, s), grid.expand(B, -1, -1)), 1)  # [B, J, m]
            J = cand.shape[1]
            inp = torch.cat((s[:, None].expand(B, J, -1), cand), -1).reshape(1, B * J, -1)
            q = critic.critic.forward_members(inp.expand(len(rows), -1, -1), rows, True)
            best = q[..., 0].mean(0).view(B, J).argmax(1)
            return cand[torch.arange(B), best].to(x.dtype)

    return pol


def main(path: str, paths: int, ensemble: bool) -> None:
    torch.set_num_threads(1)
    c = Critic.load(path)
    if c.family != "td3":
        sys.exit(f"{path}: a {c.family} checkpoint; this compares a TD3 actor with its critic")
    system = c.system
    starts = system.eval_set(system.eval_names()[1]).starts
    n_steps = round(float(c.cfg.tau) / system.dt)
    K = c.K

    def run(label: str, pol, **kw) -> None:
        t0 = time.perf_counter()
        p, _ = montecarlo.safety_probability(system, pol, starts, n_steps, paths,
                                             generator=torch.Generator().manual_seed(0), **kw)
        print(f"{label:28s} {float(torch.as_tensor(p).double().mean()):.4f}  "
              f"({time.perf_counter() - t0:.0f} s)", flush=True)

    print(f"{path}: {starts.shape[0]} states x {paths} paths x {n_steps} steps")
    for k in range(K):
        c.td3_policy = "actor"
        run(f"member {k} actor", c.policy(k))
        c.td3_policy = "greedy"  # pirl's own greedy rule (jobs/ensemble_rules.py)
        run(f"member {k} greedy (actor+grid)", c.policy(k))
    c.td3_policy = "actor"
    if ensemble:
        run("ensemble median rule", c.policy("ensemble"))
        run("ensemble greedy (all+grid)", _greedy(c, torch.arange(2 * K),
                                                  lambda h, x, s: c._pi(s, True).transpose(0, 1)),
            chunk=2048)


if __name__ == "__main__":
    args = [a for a in sys.argv[1:] if not a.startswith("--")]
    main(args[0], int(args[1]) if len(args) > 1 else 100, "--ensemble" in sys.argv)
