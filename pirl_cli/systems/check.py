"""A built system checked on sampled states before anything trains or solves on it.

Issue 22 item 7: the shapes of its dynamics, its sets and its evaluation sets are checked on
states of ``omega_D`` and ``omega_P``, and whatever is wrong is one line (a
:class:`~pirl_cli.errors.ConfigError`) naming the key and what was expected.
"""

from __future__ import annotations

import torch

from pirl_cli.errors import ConfigError


def validate_system(system) -> None:
    """Check a system's shapes and sets on sampled states; a ConfigError naming the key.

    - ``drift`` is ``[..., n]`` and ``diffusion`` ``[..., n, w]`` (``w = noise_dim``), a
      baseline controller ``[..., m]``;
    - the safe set is not empty on ``omega_D`` and ``omega_P``;
    - reach-avoid: a target set exists, lies inside ``C``, and is met by ``omega_P`` or by the
      target points;
    - every evaluation set can be built, and the critic and policy sets exist.
    """
    n, w, m = system.state_dim, system.noise_dim, system.control_dim
    g = torch.Generator().manual_seed(0)
    x = torch.cat([dom.from_unit(torch.rand(256, n, generator=g, dtype=torch.float64))
                   for dom in (system.omega_D, system.omega_P)])
    u = system.actions[torch.randint(system.num_actions, (x.shape[0],), generator=g)]

    def shape_of(fn, what: str):
        try:
            return tuple(fn().shape)
        except NotImplementedError:
            raise
        except Exception as exc:
            raise ConfigError(f"system {system.name!r}: {what} fails on states of omega_D / "
                              f"omega_P ({exc.__class__.__name__}: {exc})") from None

    got = shape_of(lambda: system.drift(x, u), "drift")
    if got != (x.shape[0], n):
        raise ConfigError(f"system.drift returns shape {list(got[1:])} per state, the state has "
                          f"{n} coordinates")
    got = shape_of(lambda: system.diffusion(x, u), "diffusion")
    if got != (x.shape[0], n, w):
        raise ConfigError(f"system.sigma: the diffusion is {' x '.join(map(str, got[1:]))}, it "
                          f"must be n x w = {n} x {w} (state_dim x noise_dim)")
    if system.has_nominal:
        got = shape_of(lambda: system.nominal(x), "the nominal controller")
        if got != (x.shape[0], m):
            raise ConfigError(f"system.nominal returns shape {list(got[1:])}, the control has "
                              f"{m} inputs")
    safe = system.is_safe(x)
    if not bool(safe.any()):
        raise ConfigError(f"system {system.name!r}: the safe set is empty on omega_D and omega_P "
                          f"(signed_distance <= 0 at all 512 sampled states)")
    if system.reach:
        try:
            hit = system.in_target(x)
        except NotImplementedError:
            raise ConfigError(f"system.problem=reach_avoid but system {system.name!r} has no "
                              f"target set (define target_distance)") from None
        pts = x[hit]
        if system.has_target_points:
            pts = torch.cat((pts, system.target_points(
                torch.rand(256, n + 1, generator=g, dtype=torch.float64))))
        if pts.shape[0] == 0:
            raise ConfigError(f"system {system.name!r}: the target set is not met by omega_P and "
                              f"has no target points (set omega_T)")
        if not bool(system.is_safe(pts).all()):
            raise ConfigError(f"system {system.name!r}: the target set reaches outside the safe "
                              f"set C (it must lie inside C)")
    if system.evaluation:
        try:
            names = system.eval_names()
            for name in {*names, *(system.evaluation.get("sets") or {})}:
                system.eval_set(name)
        except (ValueError, TypeError, KeyError) as exc:
            raise ConfigError(f"system.evaluation: {exc}") from None
