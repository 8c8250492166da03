"""The settings of ``pirl evaluate`` (``key=value`` on its command line): their defaults
(:data:`SETTINGS`), the paper's aliases, and :func:`parse_settings`, which turns the strings into
typed values and names a bad one in one line. The evaluation itself is
:func:`pirl_cli.jobs.evaluate.evaluate_checkpoint`."""

from __future__ import annotations

import yaml

from pirl_cli.config import ConfigError
from pirl_cli.jobs.critic import FORWARDS
from pirl_cli.jobs.ensemble_rules import ENSEMBLE_RANK, rank_setting, td3_policy_setting
from pirl_cli.jobs.montecarlo import noise_setting
from pirl_cli.truth.montecarlo import NOISE

SETTINGS = {"tau": None, "paths": 1000, "paths_policy": 100, "seed": 0,
            "integrator": "euler", "mc": True, "exact": True, "cache_dir": None,
            "regret_paths": 0, "critic_set": None, "policy_set": None, "control_levels": None,
            "policy_forward": "fast", "mc_noise": NOISE, "ensemble_rank": ENSEMBLE_RANK,
            "td3_policy": None,
            "progress": None}
ALIASES = {"paths_paper100": "paths_policy"}  # the paper's name on beard


def parse_settings(args: list[str]) -> dict:
    """``key=value`` strings -> settings dict; unknown keys and bad values are ConfigErrors."""
    out = dict(SETTINGS)
    for a in args:
        if "=" not in a:
            raise ConfigError(f"unexpected argument {a!r}; settings are key=value "
                              f"(keys: {', '.join(SETTINGS)})")
        key, val = a.split("=", 1)
        key = ALIASES.get(key, key)
        if key not in SETTINGS:
            raise ConfigError(f"unknown setting {key!r}; allowed: {', '.join(SETTINGS)}")
        try:  # YAML, as on Hydra's command line: true/false, numbers, null
            out[key] = yaml.safe_load(val) if val else None
        except yaml.YAMLError:
            raise ConfigError(f"{key}={val!r} cannot be parsed") from None
    casts = {"tau": float, "paths": int, "paths_policy": int, "seed": int,
             "integrator": str, "mc": bool, "exact": bool, "cache_dir": str,
             "regret_paths": int, "critic_set": str, "policy_set": str, "control_levels": int,
             "policy_forward": str, "mc_noise": str, "ensemble_rank": str, "progress": str,
             "td3_policy": str}
    for key, cast in casts.items():
        if out[key] is None:
            continue
        if key == "progress":  # true | false | null (auto: on a terminal), pirl_cli.progress
            from pirl_cli.progress import wanted

            wanted(out[key])
            continue
        if cast is bool and not isinstance(out[key], bool):
            raise ConfigError(f"{key}={out[key]!r} is invalid: use true or false")
        try:
            out[key] = cast(out[key])
        except (TypeError, ValueError):
            raise ConfigError(f"{key}={out[key]!r} is invalid: need a {cast.__name__}") from None
    for key in ("paths", "paths_policy"):
        if out[key] < 1:
            raise ConfigError(f"{key}={out[key]} is invalid: need at least 1 path per start")
    if out["control_levels"] is not None and out["control_levels"] < 2:
        raise ConfigError(f"control_levels={out['control_levels']} is invalid: need an integer "
                          f">= 2 (values per control input over the control box), or null")
    if out["policy_forward"] not in FORWARDS:
        raise ConfigError(f"policy_forward={out['policy_forward']!r} is invalid: use "
                          f"{' or '.join(FORWARDS)} (the network forward of the simulated "
                          f"policies)")
    out["mc_noise"] = noise_setting(out["mc_noise"])
    out["ensemble_rank"] = rank_setting(out["ensemble_rank"])
    if out["td3_policy"] is not None:
        out["td3_policy"] = td3_policy_setting(out["td3_policy"])
    if out["regret_paths"] < 0:
        raise ConfigError(f"regret_paths={out['regret_paths']} is invalid: need 0 (off) or "
                          f"the number of paths per start of the regret decomposition")
    return out
