"""A system from its YAML (``_target_`` and the constructor's keys), every error one line.

Issue 22 item 7: an own-system YAML is checked before its class is called, and whatever goes
wrong says which key and what was expected:

- no ``system`` or no ``_target_``: which is missing, and what a system YAML looks like;
- a ``_target_`` that cannot be imported, or is not a :class:`System` subclass: the full cause
  on one line (a module that is not on ``PYTHONPATH``, a class name typo);
- a key the constructor does not take: the key and the keys it does take;
- ``sigma: [[...], ...]``: a full constant noise matrix (``n x w``), given to any system
  (:func:`pirl_cli.systems.noise.with_noise_matrix`), its shape checked against the class;
- keys the YAML leaves out are the class's defaults, echoed once per process in one line
  (``system 'double_integrator' (my_system.DoubleIntegrator) uses the class defaults
  sigma=0.3, actions=(-1.0, 0.0, 1.0); set them in its YAML``), so nothing trains silently on
  a value nobody wrote down.
"""

from __future__ import annotations

import inspect
import logging
from typing import Any

from pirl_cli.errors import ConfigError
from pirl_cli.systems.base import System
from pirl_cli.systems.check import validate_system
from pirl_cli.systems.noise import noise_matrix_shape, with_noise_matrix

log = logging.getLogger("pirl")
_ECHOED: set[tuple] = set()
_INTERNAL = {"self", "args", "kwargs"}


def _flat(text: str) -> str:
    """An error text on one line (Hydra's and importlib's span several)."""
    return " ".join(line.strip() for line in str(text).splitlines() if line.strip())


def _short(value: Any, limit: int = 48) -> str:
    text = repr(value)
    return text if len(text) <= limit else text[:limit - 3] + "..."


def system_class(target: str) -> type:
    """The class named by ``_target_``; a one-line ConfigError with the cause otherwise."""
    from hydra.utils import get_class

    try:
        cls = get_class(target)
    except Exception as exc:  # hydra wraps the import error; its cause says what is missing
        cause = exc.__cause__ or exc
        raise ConfigError(f"system._target_={target!r} cannot be imported: "
                          f"{cause.__class__.__name__}: {_flat(cause)} (a class on PYTHONPATH, "
                          f"e.g. my_system.DoubleIntegrator)") from None
    if not (isinstance(cls, type) and issubclass(cls, System)):
        raise ConfigError(f"system._target_={target} is not a pirl_cli.systems.System subclass")
    return cls


def build(cfg_system: Any) -> System:
    """Instantiate ``cfg_system`` (a DictConfig or dict with ``_target_``), checking its keys
    first (see the module docstring); :func:`build_system` then checks its shapes and sets on
    sampled states (:func:`pirl_cli.systems.check.validate_system`)."""
    from omegaconf import DictConfig, OmegaConf

    if cfg_system is None:
        raise ConfigError("system is not set: choose one with system=beard (conf/system/*.yaml) "
                          "or your own YAML naming its class in _target_")
    spec = OmegaConf.to_container(cfg_system, resolve=True) \
        if isinstance(cfg_system, DictConfig) else dict(cfg_system)
    if not isinstance(spec, dict) or "_target_" not in spec:
        keys = ", ".join(sorted(spec)) if isinstance(spec, dict) else repr(spec)
        raise ConfigError(f"system._target_ is not set (the YAML has {keys or 'no keys'}): a "
                          f"system YAML names its class, e.g. _target_: "
                          f"my_system.DoubleIntegrator")
    target = str(spec.pop("_target_"))
    cls = system_class(target)
    params = inspect.signature(cls.__init__).parameters
    takes_any = any(p.kind is inspect.Parameter.VAR_KEYWORD for p in params.values())
    named = [k for k, p in params.items() if k not in _INTERNAL
             and p.kind not in (inspect.Parameter.VAR_POSITIONAL, inspect.Parameter.VAR_KEYWORD)]
    unknown = [k for k in spec if k not in named and not k.startswith("_")]
    if unknown and not takes_any:
        raise ConfigError(f"system.{unknown[0]} is not a parameter of {target} (it takes: "
                          f"{', '.join(named)})")
    missing = [k for k in named if k not in spec
               and params[k].default is inspect.Parameter.empty]
    if missing:
        raise ConfigError(f"system.{missing[0]} is not set: {target} needs it (its YAML gives "
                          f"{', '.join(sorted(spec)) or 'nothing'})")
    matrix = None
    if "sigma" in spec:
        try:
            shape = noise_matrix_shape(spec["sigma"])
        except ValueError as exc:
            raise ConfigError(str(exc)) from None
        if shape is not None:
            matrix = spec.pop("sigma")
    spec = {k: v for k, v in spec.items() if not k.startswith("_")}  # Hydra's _convert_ etc.
    defaults = [k for k in named if k not in spec and not (k == "sigma" and matrix is not None)]
    _echo_defaults(spec.get("name", cls.__name__), target,
                   [(k, params[k].default) for k in defaults])
    try:
        system = cls(**spec)
    except Exception as exc:  # the constructor's own message (ValueError naming the key, ...)
        raise ConfigError(f"system {spec.get('name', target)!r} cannot be built: "
                          f"{_flat(exc) or exc.__class__.__name__}") from None
    if matrix is not None:
        try:
            system = with_noise_matrix(system, matrix)
        except ValueError as exc:
            raise ConfigError(str(exc)) from None
    return system


def build_system(cfg_system: Any) -> System:
    """:func:`build` the system, then check its shapes and sets on sampled states
    (:func:`~pirl_cli.systems.check.validate_system`): what every job calls on ``cfg.system``."""
    system = build(cfg_system)
    validate_system(system)
    return system


def _echo_defaults(name: str, target: str, defaults: list[tuple[str, Any]]) -> None:
    """One line, once per process, naming the constructor defaults a YAML left implicit."""
    if not defaults:
        return
    key = (target, tuple(k for k, _ in defaults))
    if key in _ECHOED:
        return
    _ECHOED.add(key)
    shown = ", ".join(f"{k}={_short(v)}" for k, v in defaults)
    log.warning(f"pirl: system {name!r} ({target}) uses the class defaults {shown}; set them "
                f"in its YAML to make them explicit")
