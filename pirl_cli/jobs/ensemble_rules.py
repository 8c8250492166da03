"""How a TD3-PIRL checkpoint turns its members' actors and critics into controls (evaluate's,
montecarlo's and export's settings): the ensemble's rule among the members' controls
(``ensemble_rank``) and each member's own control (``td3_policy``: its actor, or the best of the
actor's control and the grid of the box for its critic).

Pure functions over tensors; :class:`pirl_cli.jobs.critic.TD3Critic` applies them.
"""

from __future__ import annotations

import torch

from pirl_cli.errors import ConfigError

# how a TD3 ensemble ranks its members' controls (evaluate's ``ensemble_rank``): ``q1``, the
# members' mean first twin Q_1 (what each actor maximises; K^2 critic forwards per state), or
# ``value``, the members' mean value as ``TD3Critic.value`` reports it (the twins' mean or min,
# ``algorithm.value``: 2 K^2 forwards, 95% of a K = 8 evaluation: README "Evaluation speed");
# or a vote of the actors, no critic forward: ``medoid``, the member control with the least
# summed distance to the others (box-normalised; ties, which a 1-D even K makes between its
# two middle controls, go to the one nearer the members' mean), or ``median``, the
# coordinate-wise median of the members' controls (the mean of the middle two for even K)
ENSEMBLE_RANKS = ("q1", "value", "medoid", "median")
VOTES = ("medoid", "median")  # the rules that read no critic
# the default: the median, measured against q1 paired on tuning checkpoints (beard and planar
# K = 4, seeds 0-3; interval c = 2 K = 8, seeds 8-15): -0.0003 +- 0.0002, +0.0001 +- 0.0003,
# -0.0006 +- 0.0006 in the ensemble policy's mean on the policy set, at a fourth to a tenth of
# the Monte Carlo's time (README "Evaluation speed"; the medoid lost more: up to -0.0010)
ENSEMBLE_RANK = "median"


def _choice(key: str, value, default: str, choices: tuple[str, ...], what: str) -> str:
    """``value`` (None: ``default``) if it is one of ``choices``, else a one-line ConfigError
    naming them and ``what`` they mean."""
    got = default if value is None else str(value)
    if got not in choices:
        raise ConfigError(f"{key}={got!r} is invalid: use {', '.join(choices)} ({what})")
    return got


def rank_setting(value) -> str:
    """The ``ensemble_rank`` setting of evaluate and montecarlo (None: :data:`ENSEMBLE_RANK`),
    or a one-line ConfigError naming the choices."""
    return _choice("ensemble_rank", value, ENSEMBLE_RANK, ENSEMBLE_RANKS,
                   "how a TD3 ensemble picks among its members' controls: their mean Q_1, "
                   "their mean value, the medoid or the median of the controls")


def vote(pis: torch.Tensor, half: torch.Tensor, rule: str) -> torch.Tensor:
    """The actors' vote among the members' controls ``pis [K, B, m]`` (``half [m]``: the
    box's half-widths, so every input counts in units of its range): ``[B, m]``.

    ``medoid``: the control ``pi_j`` with the least ``sum_k |v_j - v_k|`` (``v = pi / half``,
    Euclidean), one of the members' own; its ties (a 1-D ensemble of even K has one between
    its two middle controls, up to rounding) go to the least ``sum_k |v_j - v_k|^2`` (nearer
    the mean), then the lowest member; sums within a relative 1e-9 of the least count as tied
    (their float64 rounding is ~1e-15).
    ``median``: per input, the median over members (the mean of the middle two for even K).
    Every sum runs over members in a fixed order in float64, so the choice is the same on
    every CPU."""
    if rule == "median":
        srt = pis.sort(0).values
        K = pis.shape[0]
        return (srt[(K - 1) // 2] + srt[K // 2]) / 2 if K % 2 == 0 else srt[K // 2]
    v = (pis.to(torch.float64) / half.to(torch.float64))  # [K, B, m]
    K = v.shape[0]
    d1 = torch.zeros(v.shape[:2], dtype=torch.float64)
    d2 = torch.zeros(v.shape[:2], dtype=torch.float64)
    for k in range(K):
        sq = torch.zeros_like(d1)  # [K, B]: summed input by input, not by a reduction kernel
        for i in range(v.shape[-1]):
            sq += (v[..., i] - v[k, :, i]) ** 2
        d1 += sq.sqrt()
        d2 += sq
    best = d1.min(0).values
    tied = d1 <= best * (1.0 + 1e-9) + 1e-300
    j = torch.where(tied, d2, torch.full_like(d2, float("inf"))).argmin(0)  # lowest index
    return pis.gather(0, j[None, :, None].expand(1, -1, pis.shape[-1]))[0]


# each TD3 member's own control at evaluation (``algorithm.policy``; evaluate's and
# montecarlo's ``td3_policy`` override it): ``actor``, its actor's ``pi(s)``; or ``greedy``, the
# best of ``pi(s)`` and the grid of the box (``algorithm.target_levels``, the grid of
# ``target_max = grid``) for the member's value (its twins' mean or min, ``algorithm.value``).
# Why greedy: with ``target_max = grid`` the critics' TD and Bellman targets are the value of
# that greedy policy, not of the actor (learn/td3.py ``target_value``), so the greedy policy is
# the one the critic estimates, and the actor lags it (docs/systems/ABLATION.md, "the actor's
# lag": dubins members 0.7322-0.7399 against 0.7409-0.7450, cart-pole 0.39-0.66 against
# 0.66-0.75). Its cost: 1 + G controls through both twins per member and state.
TD3_POLICIES = ("actor", "greedy")
GREEDY_BLOCK = 1024  # states per block of the greedy rule's critic forward (no number hangs on it)


def td3_policy_setting(value, default: str = "actor") -> str:
    """The ``td3_policy`` setting (None: ``default``, the checkpoint's ``algorithm.policy``), or
    a one-line ConfigError naming the choices."""
    return _choice("td3_policy", value, default, TD3_POLICIES,
                   "each TD3 member's control: its actor's, or the best of the actor's control "
                   "and the grid of the box for the member's critic")


def greedy_controls(score, s: torch.Tensor, a: torch.Tensor, grid: torch.Tensor,
                    block: int = GREEDY_BLOCK) -> torch.Tensor:
    """The greedy rule: per member row ``j`` and state ``l``, the best of the candidates
    ``a[j, l]`` (the actor's control) and the grid's ``G`` controls for ``score``.

    ``s [J, L, d]`` the network inputs ``[h, x]``, ``a [J, L, m]``, ``grid [G, m]``;
    ``score(s_c [J, R, d], u_c [J, R, m]) -> [J, R]`` the member rows' values of the controls
    ``u_c`` at ``s_c``. Returns ``[J, L, m]``. Ties go to the actor, then the lowest grid index
    (argmax's first maximum). The states run in blocks of ``block`` (each state's candidates
    in one forward; the forward's rows are independent of the batch, learn/model.py)."""
    L = s.shape[1]
    if L <= block:  # one block, written shape-free so that export's trace holds at any size
        return _greedy_block(score, s, a, grid)
    return torch.cat([_greedy_block(score, s[:, lo:lo + block], a[:, lo:lo + block], grid)
                      for lo in range(0, L, block)], 1)


def _greedy_block(score, s: torch.Tensor, a: torch.Tensor, grid: torch.Tensor) -> torch.Tensor:
    """:func:`greedy_controls` on one block of states."""
    C, d, m = 1 + grid.shape[0], s.shape[-1], a.shape[-1]
    cand = torch.cat((a[:, :, None], a[:, :, None, :] * 0 + grid.to(a.dtype)), 2)  # [J, n, C, m]
    sc = s[:, :, None].expand(-1, -1, C, -1).reshape(s.shape[0], -1, d)
    q = score(sc, cand.reshape(s.shape[0], -1, m)).view(s.shape[0], -1, C)
    best = q.argmax(-1)  # [J, n]
    return cand.gather(2, best[..., None, None].expand(-1, -1, 1, m))[:, :, 0]
