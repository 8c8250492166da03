"""``pirl export CKPT [out=PATH]``: a checkpoint's ensemble as a TorchScript module that a
controller loads without pirl (issue 22 item 6).

The module's ``forward(s)`` takes ``s [B, 1 + n]`` float64, the remaining horizon ``h`` and then
the state ``x`` (the network's own input ``[h, x]``, docs/design.md §3), and returns
``(safety [B], control [B, m])``, both float64:

- ``safety``: the ensemble's critic, the mean over the K members of their estimates (DQN:
  ``max_a Q_k([h, x], a)``; TD3: ``Q_k([h, x], pi_k([h, x]))``, the twins' min or mean as the run
  chose) -- what ``pirl evaluate`` reports as the ensemble's ``critic_grid``;
- ``control``: the ensemble's policy -- DQN: the action greedy on the members' mean ``Q``; TD3:
  per input the median of the members' actor controls (:mod:`pirl_cli.jobs.critic`, the
  default ``ensemble_rank`` of ``pirl evaluate``; ``ensemble_rank=q1``: among them the one
  with the highest mean ``Q_1`` over the members; ``td3_policy=greedy``: among the members'
  greedy controls, :mod:`pirl_cli.jobs.ensemble_rules`), through
  the training forward (``torch.tanh``): the policy that ``pirl evaluate policy_forward=exact``
  simulates (its default ``fast`` forward rounds tanh differently, within 1.8e-7, README
  "Evaluation speed").

How: the module is a trace (``torch.jit.trace``) of exactly those :class:`~pirl_cli.jobs.critic.
Critic` methods, so it runs the model's own forward (its input map, its periodic encoding,
whatever :meth:`pirl_cli.learn.model.EnsembleMLP.forward` becomes) with the weights as constants.
The module pads its input to a multiple of the model's row alignment as pirl's forward does (a
scripted step, kept inside the trace) and the trace is taken at such a batch, where the forward
neither pads nor trims (its only shape-dependent branches), so the graph holds for every batch
size; :func:`export` checks it, bit for bit, at several sizes against the critic itself before
writing. Usage in a controller::

    import torch
    m = torch.jit.load("policy.pt")
    safety, u = m(torch.tensor([[2.0, 0.1, -0.3]], dtype=torch.float64))

ONNX is not offered: no ONNX runtime is installed here to test an export against, and an
untested format would be a promise the tests do not keep (``format=`` names the one format).
"""

from __future__ import annotations

import os
from pathlib import Path

import torch

from pirl_cli.errors import ConfigError
from pirl_cli.jobs.critic import Critic, DQNCritic
from pirl_cli.jobs.ensemble_rules import VOTES, rank_setting, td3_policy_setting, vote
from pirl_cli.learn.layout import ALIGN

TRACE_ROWS = 4 * ALIGN  # a multiple of ALIGN: the forward's padding branch is not taken
CHECK_ROWS = (1, 7, 33, 1000)  # batch sizes the exported module is checked at
FORMATS = ("torchscript",)


@torch.jit.script
def _pad_rows(s: torch.Tensor, align: int) -> torch.Tensor:
    """``s [B, d]`` with zero rows up to a multiple of ``align`` (scripted: inside the trace it
    keeps its branch, so every batch size is padded as pirl's forward pads it)."""
    pad = (align - s.shape[0] % align) % align
    # always a new tensor (zero rows appended or none): returning ``s`` itself would make the
    # tracer take the input for this function's output and read the padded length in _trim
    return torch.cat((s, torch.zeros(pad, s.shape[1], dtype=s.dtype)), 0)


@torch.jit.script
def _trim_rows(t: torch.Tensor, like: torch.Tensor) -> torch.Tensor:
    """``t [K, Bp, ...]`` cut to its first ``len(like)`` rows (scripted: the length is read at
    run time)."""
    return t[:, :like.shape[0]]


class EnsemblePolicy(torch.nn.Module):
    """``s [B, 1 + n] -> (safety [B], control [B, m])`` of a loaded critic (see the module
    docstring); traced by :func:`export`, not meant to be scripted."""

    def __init__(self, critic: Critic):
        super().__init__()
        self.critic = critic

    def forward(self, s: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        c = self.critic
        # pirl's forward pads every batch to a multiple of ALIGN rows (learn/model.py); padding
        # here first makes the traced graph see such a batch at every size, bit for bit pirl's
        sp = _pad_rows(s, ALIGN)
        with torch.no_grad():  # outputs trimmed to the B rows before any mean over members
            if isinstance(c, DQNCritic):  # as DQNCritic.value / ensemble_actions
                q = _trim_rows(c.model(sp.to(c.model.theta.dtype).unsqueeze(0).expand(
                    c.K, -1, -1)), s)  # [K, B, A]
                safety = q.max(-1).values.to(torch.float64).mean(0)
                control = c.system.actions.to(q.dtype)[q.mean(0).argmax(-1)]
            else:  # as TD3Critic.value / ensemble_actions (its _choose)
                st = sp.to(c.actor.theta.dtype)
                pis = c._pi(st)  # [K, Bp, m]
                safety = _trim_rows(c._q(st, pis), s).to(torch.float64).mean(0)
                if c.ensemble_rank in VOTES:  # the actors' vote (no critic)
                    control = vote(_trim_rows(pis, s), c.half, c.ensemble_rank)
                else:
                    vals = _trim_rows(c._scores(st, pis), s)  # [K (candidate), B]
                    pis = _trim_rows(pis, s)
                    control = pis.gather(0, vals.argmax(0)[None, :, None].expand(
                        1, -1, pis.shape[-1]))[0]
        return safety, control.to(torch.float64)


def reference(critic: Critic, s: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """pirl's own ensemble estimate and control at ``s [B, 1 + n]`` (what the export must
    reproduce): the critic's ``value(h, x).mean(0)`` and its ensemble policy (the
    ``policy("ensemble", "exact")`` that ``pirl evaluate policy_forward=exact`` simulates; the
    default ``fast`` forward differs from it by rounding, README "Evaluation speed")."""
    h, x = s[:, 0], s[:, 1:]
    with torch.no_grad():
        return (critic.value(h, x).double().mean(0),
                critic._ensemble_actions_h(h, x).double())


def example_inputs(critic: Critic, rows: int, seed: int = 0) -> torch.Tensor:
    """``[rows, 1 + n]`` float64: horizons in ``[0, tau]`` and states uniform on omega_P (the
    states the critic was trained on), for tracing and checking."""
    g = torch.Generator().manual_seed(seed)
    box = critic.system.omega_P
    x = box.from_unit(torch.rand(rows, box.dim, generator=g, dtype=torch.float64))
    h = float(critic.cfg.tau) * torch.rand(rows, 1, generator=g, dtype=torch.float64)
    return torch.cat((h, x), dim=1)


def export(checkpoint: str | Path, out: str | Path | None = None,
           format: str = "torchscript", ensemble_rank: str | None = None,
           td3_policy: str | None = None) -> dict:
    """Write the ensemble of ``checkpoint`` as a TorchScript module at ``out`` (default
    ``policy.pt`` beside the checkpoint), atomically; return what was written. A traced
    module that disagrees with the critic at any checked batch size is not written
    (RuntimeError). ``ensemble_rank`` (TD3; None: ``pirl evaluate``'s default): how the
    ensemble picks its control, as for ``pirl evaluate``; ``td3_policy`` (TD3; None: the run's
    ``algorithm.policy``): each member's control, its actor's or the greedy rule's."""
    if format not in FORMATS:
        raise ConfigError(f"format={format!r} is invalid: use one of {', '.join(FORMATS)}")
    rank = rank_setting(ensemble_rank)
    critic = Critic.load(checkpoint)
    if critic.family == "td3":
        critic.ensemble_rank = rank
        critic.td3_policy = td3_policy_setting(td3_policy, critic.td3_policy)
    out = Path(out) if out is not None else Path(checkpoint).with_name("policy.pt")
    if out.is_dir():
        raise ConfigError(f"out={str(out)!r} is a directory: give a file path")
    module = EnsemblePolicy(critic).eval()
    example = example_inputs(critic, TRACE_ROWS)
    import warnings

    with torch.no_grad(), warnings.catch_warnings():
        # the forward's shape branches are constant at TRACE_ROWS (the module docstring)
        warnings.simplefilter("ignore", torch.jit.TracerWarning)
        traced = torch.jit.trace(module, (example,), check_trace=False)
    worst = 0.0
    for i, rows in enumerate(CHECK_ROWS):
        s = example_inputs(critic, rows, seed=1 + i)
        got, want = traced(s), reference(critic, s)
        for g, w in zip(got, want, strict=True):
            if g.shape != w.shape or not torch.equal(g, w):
                raise RuntimeError(f"pirl export: the traced module disagrees with the critic "
                                   f"at a batch of {rows} rows; nothing written")
        worst = max(worst, rows)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".{out.name}.tmp-{os.getpid()}")
    try:
        traced.save(str(tmp))
        os.replace(tmp, out)
    finally:
        if tmp.exists():
            tmp.unlink()
    n, m = critic.system.state_dim, critic.system.control_dim
    return {"checkpoint": str(checkpoint), "file": str(out), "format": format,
            "family": critic.family, "members": critic.K,
            **({"ensemble_rank": critic.ensemble_rank, "td3_policy": critic.td3_policy}
               if critic.family == "td3" else {}),
            "system": critic.system.name,
            "input": f"[B, {1 + n}] float64: h, then {', '.join(critic.system.state_names)}",
            "output": f"(safety [B], control [B, {m}]) float64",
            "checked_batch_sizes": list(CHECK_ROWS)}


def print_export(result: dict) -> None:
    """The written file and its interface, one line each."""
    print(f"pirl export: {result['members']}-member {result['family']} ensemble of "
          f"{result['system']} -> {result['file']} ({result['format']})")
    print(f"  forward(s): s {result['input']} -> {result['output']}")


def parse_settings(args: list[str]) -> dict:
    """``out=PATH format=torchscript ensemble_rank=... td3_policy=...`` -> keyword arguments of
    :func:`export`; anything else is a ConfigError naming it."""
    out: dict = {}
    for a in args:
        if "=" not in a:
            raise ConfigError(f"unexpected argument {a!r}; settings are key=value (keys: out, "
                              f"format, ensemble_rank, td3_policy)")
        key, val = a.split("=", 1)
        if key not in ("out", "format", "ensemble_rank", "td3_policy"):
            raise ConfigError(f"unknown setting {key!r}; allowed: out, format, ensemble_rank, "
                              f"td3_policy")
        out[key] = val
    return out
