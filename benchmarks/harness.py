"""What every benchmark script shares (issue 21: one harness, not a copy per script).

- :func:`out` / :func:`loud`: the ``name = value`` lines the scripts print, and the loud
  ``!!!`` problems that make a script's exit status 1 (:data:`PROBLEMS`);
- :func:`compose_cfg`: the training config composed with Hydra's compose API;
- :func:`activation_module` / :func:`mlp`: the straightforward ``torch.nn`` networks of the
  naive baselines, with the project's activations;
- :class:`Sentinels`: counting call-through wrappers that show which implementation a training
  step takes (the fused hot path, never the reference implementations);
- :func:`interleaved`: round-robin timing blocks, so that load from other processes hits every
  contender alike;
- :func:`rel`: the relative max-abs difference of two tensors.

The scripts import it as ``from harness import ...`` (the benchmarks folder is on ``sys.path``
when a script in it runs); importing it also puts the repository root on ``sys.path``.
"""

from __future__ import annotations

import argparse
import contextlib
import statistics
import sys
import time
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path

import torch
from hydra import compose, initialize_config_module
from torch import nn

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import pirl_cli.learn.losses as losses_mod  # noqa: E402
from pirl_cli.learn.activations import ACTIVATIONS  # noqa: E402
from pirl_cli.learn.model import EnsembleMLP  # noqa: E402

PROBLEMS: list[str] = []  # every loud message, for the summary and the exit status


def out(name: str, value) -> None:
    """One ``name = value`` line (floats to 4 significant digits)."""
    if isinstance(value, float):
        value = f"{value:.4g}"
    print(f"{name} = {value}", flush=True)


def loud(msg: str) -> None:
    """A problem: printed with ``!!!`` and remembered for the exit status."""
    PROBLEMS.append(msg)
    print(f"!!! {msg}", flush=True)


def compose_cfg(*overrides: str):
    """The composed training config (``conf/config.yaml``) with ``overrides``."""
    with initialize_config_module("pirl_cli.conf", version_base="1.3"):
        return compose("config", overrides=list(overrides))


class _Fn(nn.Module):
    def __init__(self, fn: Callable):
        super().__init__()
        self.fn = fn

    def forward(self, x):
        return self.fn(x)


def activation_module(name: str) -> nn.Module:
    """The activation ``network.activation=name`` as a ``torch.nn`` module."""
    return nn.Tanh() if name == "tanh" else _Fn(ACTIVATIONS[name].phi)


def mlp(widths: Sequence[int], activation: str, dtype: torch.dtype) -> nn.Sequential:
    """``widths[0] -> ... -> widths[-1]``, the activation between the linear layers."""
    layers: list[nn.Module] = []
    for i, (fi, fo) in enumerate(zip(widths[:-1], widths[1:], strict=True)):
        layers.append(nn.Linear(fi, fo, dtype=dtype))
        if i < len(widths) - 2:
            layers.append(activation_module(activation))
    return nn.Sequential(*layers)


class Sentinels:
    """Counting call-through wrappers.

    ``install_reference`` wraps the reference implementations (``reference_loss_terms``,
    ``reference_pde_residual`` in every ``pirl_cli`` module holding them, and
    ``EnsembleMLP.reference_jet``), which training must never call; ``wrap_hot`` wraps a name
    on the hot path of one module (e.g. ``pirl_cli.learn.dqn.fused_terms_and_grad``) and
    ``unwrap_hot`` restores it, so that the timing pays not even a wrapper's cost. Inside
    :meth:`off`, calls are not counted (the benchmark's own checks call the references).
    """

    REFERENCE = ("reference_loss_terms", "reference_pde_residual", "EnsembleMLP.reference_jet")

    def __init__(self, *hot: str):
        self.calls = {k: 0 for k in (*self.REFERENCE, *hot)}
        self.counting = True
        self.installed = False
        self._hot: dict[str, tuple[object, str, object]] = {}

    def _wrap(self, key: str, fn: Callable) -> Callable:
        def wrapper(*args, **kwargs):
            if self.counting:
                self.calls[key] += 1
            return fn(*args, **kwargs)
        return wrapper

    @contextlib.contextmanager
    def off(self) -> Iterator[None]:
        self.counting = False
        try:
            yield
        finally:
            self.counting = True

    def install_reference(self) -> None:
        if self.installed:
            return
        self.installed = True
        for key in ("reference_loss_terms", "reference_pde_residual"):
            orig = getattr(losses_mod, key)
            w = self._wrap(key, orig)
            for mod in [m for n, m in sys.modules.items() if n.startswith("pirl_cli")]:
                if getattr(mod, key, None) is orig:
                    setattr(mod, key, w)
        EnsembleMLP.reference_jet = self._wrap("EnsembleMLP.reference_jet",
                                               EnsembleMLP.reference_jet)

    def wrap_hot(self, key: str, owner: object, attr: str) -> None:
        """Count the calls of ``owner.attr`` (a module's function or a class's method) as
        ``key``."""
        orig = self._hot[key][2] if key in self._hot else getattr(owner, attr)
        self._hot[key] = (owner, attr, orig)
        setattr(owner, attr, self._wrap(key, orig))

    def unwrap_hot(self) -> None:
        for owner, attr, orig in self._hot.values():
            setattr(owner, attr, orig)

    def reference_calls(self) -> int:
        return sum(self.calls[k] for k in self.REFERENCE)


def interleaved(contenders: dict[str, Callable[[], None]], steps: dict[str, int], reps: int
                ) -> dict[str, list[float]]:
    """Seconds per call of each contender, ``reps`` round-robin blocks of ``steps[name]``."""
    times: dict[str, list[float]] = {k: [] for k in contenders}
    for _ in range(reps):
        for name, fn in contenders.items():
            t0 = time.perf_counter()
            for _ in range(steps[name]):
                fn()
            times[name].append((time.perf_counter() - t0) / steps[name])
    return times


def rel(a: torch.Tensor, b: torch.Tensor) -> float:
    """``max |a - b| / max |b|`` in float64 (``b`` of all zeros: the absolute difference)."""
    a, b = a.double(), b.double()
    return float((a - b).abs().max() / b.abs().max().clamp(min=1e-30))


# --- the naive-versus-ours timing report of bench_systems.py and bench_td3.py ----------------
KS = {"naive": 1, "ours_K1": 1, "ours_K8": 8}  # members per step of each contender


def preamble(sizes: Sequence[str], reps: int, n_steps: dict[str, int]) -> None:
    """The run's settings as ``name = value`` lines."""
    print(f"sizes = {' '.join(sizes)}")
    out("threads", torch.get_num_threads())
    out("torch", torch.__version__)
    out("blocks", reps)
    out("steps_per_block", " ".join(f"{k}:{v}" for k, v in n_steps.items()))


def time_contenders(contenders: dict[str, Callable[[], None]], steps: dict[str, int], reps: int,
                    sentinels: Sentinels) -> tuple[dict[str, list[float]], dict[str, float]]:
    """Warm up (5 calls each), time interleaved, and check that no reference implementation
    was called while timing; returns the block times and their medians."""
    calls_before = sentinels.reference_calls()
    for fn in contenders.values():
        for _ in range(5):
            fn()
    t = interleaved(contenders, steps, reps)
    if sentinels.reference_calls() != calls_before:
        loud(f"SLOW PATH while timing: reference calls {sentinels.calls}")
    return t, {k: statistics.median(v) for k, v in t.items()}


def naive_vs_ours(name: str, t: dict[str, list[float]], med: dict[str, float]
                  ) -> tuple[float, float, float]:
    """Print the per-step, per-update-per-seed times and the ratios of system ``name``; return
    the median seconds per update per seed of naive, ours at K = 1 and ours at K = 8."""
    for k, K in KS.items():
        key = f"{name}/{k}"
        out(f"{name}_{k}_ms_per_step", 1e3 * med[key])
        out(f"{name}_{k}_ms_per_step_min", 1e3 * min(t[key]))
        out(f"{name}_{k}_ms_per_update_per_seed", 1e3 * med[key] / K)
    nv = med[f"{name}/naive"]
    k1, k8 = med[f"{name}/ours_K1"], med[f"{name}/ours_K8"] / 8
    out(f"{name}_ratio_naive_over_ours_K1", nv / k1)
    out(f"{name}_ratio_naive_over_ours_K8_per_seed", nv / k8)
    return nv, k1, k8


def table_row(name: str, dims: Sequence[int], nv: float, k1: float, k8: float,
              *cells: str) -> str:
    """One Markdown row: system, dims, naive ms, ours K=1 ms (ratio), ours K=8 ms (ratio),
    then ``cells``."""
    return (f"| {name} | {'/'.join(map(str, dims))} | {1e3 * nv:.3g} | "
            f"{1e3 * k1:.3g} ({nv / k1:.1f}x) | {1e3 * k8:.3g} ({nv / k8:.1f}x) | "
            + "".join(f"{c} | " for c in cells).rstrip())


def exit_on_problems() -> None:
    """Print every loud problem and exit with status 1 if there was any."""
    if PROBLEMS:
        print()
        print(f"!!! {len(PROBLEMS)} PROBLEM(S):")
        for p in PROBLEMS:
            print(f"!!!   {p}")
        raise SystemExit(1)


# --- pieces of the naive baselines ------------------------------------------------------------
class NaiveMemory:
    """The naive baselines' replay memory: ring buffers ``s, a, r, s2, done`` of ``capacity``
    transitions (``a`` of shape ``action_shape``: ``()`` for an index, ``(m,)`` for a control)."""

    def __init__(self, capacity: int, state_width: int, dtype: torch.dtype,
                 action_shape: tuple[int, ...] = (), action_dtype: torch.dtype = torch.long):
        self.cap, self.ptr, self.size = int(capacity), 0, 0
        self.buf = {"s": torch.zeros(self.cap, state_width, dtype=dtype),
                    "a": torch.zeros(self.cap, *action_shape, dtype=action_dtype),
                    "r": torch.zeros(self.cap, dtype=dtype),
                    "s2": torch.zeros(self.cap, state_width, dtype=dtype),
                    "done": torch.zeros(self.cap, dtype=torch.bool)}

    def push(self, s, a, r: float, s2, done: bool) -> None:
        i = self.ptr
        self.buf["s"][i], self.buf["a"][i], self.buf["r"][i] = s, a, r
        self.buf["s2"][i], self.buf["done"][i] = s2, done
        self.ptr, self.size = (i + 1) % self.cap, min(self.size + 1, self.cap)


def adam_and_soft_update(opt: torch.optim.Optimizer, loss: torch.Tensor, net: nn.Module,
                         target: nn.Module, eta: float) -> None:
    """One optimiser step on ``loss``, then ``target <- (1 - eta) target + eta net``."""
    opt.zero_grad()
    loss.backward()
    opt.step()
    with torch.no_grad():
        for p, pt in zip(net.parameters(), target.parameters(), strict=True):
            pt.lerp_(p, eta)


def warm_naive(name: str, naive, cfg, action_word: str, action_dim: int) -> tuple[int, ...]:
    """Fill the naive baseline's memory a little (``learning_starts + 20`` steps) and print the
    system's dims, problem and loss weights; returns ``(state, noise, action_dim)``."""
    for _ in range(int(cfg.algorithm.learning_starts) + 20):
        naive.step()
    s = naive.system
    dims = (s.state_dim, s.noise_dim, action_dim)
    out(f"{name}_dims_state_noise_{action_word}", "/".join(map(str, dims)))
    out(f"{name}_problem", s.problem)
    out(f"{name}_lam_mu", f"{naive.lam:g} {naive.mu:g}")
    return dims


class NaiveEpisodes:
    """The naive baselines' environment loop (one transition per :meth:`step`, reach-avoid
    semantics through :func:`pirl_cli.learn.problem.transition`), written out plainly.

    A subclass sets ``system, dtype, gen, N_D, n_x, w, eps, eps_min, eps_decay,
    learning_starts, mem`` and ``n = x = start = None``, and supplies :meth:`act` (the action
    stored in memory and its control) and ``update``."""

    def _u(self, *shape):
        return torch.rand(*shape, generator=self.gen, dtype=self.dtype)

    def _randn(self, *shape):
        return torch.randn(*shape, generator=self.gen, dtype=self.dtype)

    def act(self, s_cur: torch.Tensor) -> tuple[object, torch.Tensor]:
        raise NotImplementedError

    def step(self) -> None:
        from pirl_cli.learn import problem

        s = self.system
        if self.n is None:  # reset; a start already absorbing is one terminal transition
            self.n, self.x = self.N_D, s.omega_D.from_unit(self._u(self.n_x))
            self.start = problem.start_status(s, self.x)
        s_cur = torch.cat((torch.tensor([self.n * s.dt], dtype=self.dtype), self.x))
        a, u = self.act(s_cur)
        xi = self._randn(self.w)
        success, _, x2, done = problem.transition(s, torch.tensor(self.n), self.x, u, xi,
                                                  start=self.start)
        done = bool(done)
        s_next = torch.cat((torch.tensor([(self.n - 1) * s.dt], dtype=self.dtype), x2))
        self.mem.push(s_cur, a, float(success), s_next, done)
        self.n, self.x, self.start = (None, None, None) if done else (self.n - 1, x2, None)
        self.eps = max(self.eps_min, self.eps * (1 - self.eps_decay))
        if self.mem.size >= self.learning_starts:
            self.update()


def warmed_trainer(cfg):
    """``build_trainer(cfg)`` stepped past ``learning_starts`` (every later step updates)."""
    from pirl_cli.jobs.train import build_trainer

    tr = build_trainer(cfg)
    for _ in range(int(cfg.algorithm.learning_starts) + 20):
        tr.step(10**9)
    return tr


def system_parser(doc: str, systems: Sequence[str]) -> argparse.ArgumentParser:
    """The options every per-system benchmark takes: ``--quick``, ``--threads``, ``--systems``
    (a script adds its own and calls :func:`parse_systems`)."""
    ap = argparse.ArgumentParser(description=doc.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer timing blocks (about a minute)")
    ap.add_argument("--threads", type=int, default=1, help="torch intra-op threads")
    ap.add_argument("--systems", default=",".join(systems),
                    help=f"comma-separated systems (default: {','.join(systems)})")
    return ap


def parse_systems(ap: argparse.ArgumentParser) -> tuple[argparse.Namespace, list[str]]:
    """Parse, set torch's threads, and return the options and the list of systems."""
    opt = ap.parse_args()
    torch.set_num_threads(opt.threads)
    return opt, [n.strip() for n in opt.systems.split(",") if n.strip()]
