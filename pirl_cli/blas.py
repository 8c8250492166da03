"""Bit-reproducible BLAS: MKL's strict conditional-numerical-reproducibility (CNR) mode.

Why: the CPU build of torch calls MKL for every matrix product. Without CNR, MKL's ``sgemm``
picks its kernel (and so its rounding) by the *alignment of its output pointer*: on an AMD EPYC
(AVX2) an output 5-11 columns wide rounds differently when it starts 4 or 8 bytes past a 64-byte
boundary. An ensemble's member ``k`` writes its block ``k * rows * width`` floats into a batched
buffer, a standalone run at offset 0, so "member k equals its standalone run" held only where the
sizes happened to be multiples of 16 floats. ``MKL_CBWR=AUTO,STRICT`` makes the result
independent of alignment (and of the thread count), at no measurable cost
(``benchmarks/bench_update.py``, README "Reproducibility").

MKL reads ``MKL_CBWR`` when it first runs, so :mod:`pirl_cli` sets it (unless the user set it)
before anything imports torch; :func:`ensure_strict` then checks the mode through MKL's own
query and, where torch was imported and MKL initialised before pirl (a user's script that
imports torch first), sets it through MKL's service call. The second half of the promise
(every member's slice of a batched buffer 64-byte aligned) is in :mod:`pirl_cli.learn.model`.
"""

from __future__ import annotations

import ctypes
import os
import warnings
from functools import lru_cache
from pathlib import Path

STRICT_ENV = "AUTO,STRICT"
# MKL's constants (mkl_cbwr.h)
_CBWR_ALL = -1  # MKL_CBWR_ALL (~0)
_CBWR_AUTO = 2
_CBWR_STRICT = 0x10000
_CBWR_SUCCESS = 0


def _left_alone() -> bool:
    """``PIRL_BLAS_STRICT=0``: leave MKL in its own default mode (for the benchmark that
    measures what strict mode costs, benchmarks/bench_alignment.py)."""
    return os.environ.get("PIRL_BLAS_STRICT", "1") == "0"


def set_env_default() -> None:
    """``MKL_CBWR=AUTO,STRICT`` in this process's environment unless the user chose a mode
    (and so in every subprocess it starts); effective only before MKL's first call."""
    if not os.environ.get("MKL_CBWR") and not _left_alone():
        os.environ["MKL_CBWR"] = STRICT_ENV


@lru_cache(maxsize=1)
def _mkl() -> ctypes.CDLL | None:
    """The library holding torch's MKL (statically linked into ``libtorch_cpu``), or None for a
    torch without MKL (e.g. an OpenBLAS build): then there is no such mode to set."""
    import torch

    if not torch.backends.mkl.is_available():
        return None
    lib_dir = Path(torch.__file__).resolve().parent / "lib"
    for name in ("libtorch_cpu.so", "libtorch_cpu.dylib", "torch_cpu.dll"):
        path = lib_dir / name
        if path.exists():
            try:
                lib = ctypes.CDLL(str(path))
                lib.mkl_serv_cbwr_get.restype = ctypes.c_int
                lib.mkl_serv_cbwr_set.restype = ctypes.c_int
                return lib
            except (OSError, AttributeError):
                return None
    return None


def mode() -> str:
    """The MKL CNR mode in force, for logs and run metadata: ``"strict"``, ``"not strict
    (MKL_CBWR=...)"``, or ``"no MKL"``."""
    lib = _mkl()
    if lib is None:
        return "no MKL"
    if lib.mkl_serv_cbwr_get(_CBWR_ALL) & _CBWR_STRICT:
        return "strict"
    return f"not strict (MKL_CBWR={os.environ.get('MKL_CBWR', '')!r})"


def ensure_strict() -> str:
    """Make MKL's strict CNR mode hold (see the module docstring) and return :func:`mode`.

    A mode the user chose through ``MKL_CBWR`` is respected, and ``PIRL_BLAS_STRICT=0`` leaves
    MKL alone; otherwise strict is set, and a warning says where it cannot be.
    """
    lib = _mkl()
    if lib is None:
        return "no MKL"
    if os.environ.get("MKL_CBWR") in (None, "", STRICT_ENV) and not _left_alone():
        if not lib.mkl_serv_cbwr_get(_CBWR_ALL) & _CBWR_STRICT:
            rc = lib.mkl_serv_cbwr_set(_CBWR_AUTO | _CBWR_STRICT)
            if rc != _CBWR_SUCCESS:
                warnings.warn(
                    f"pirl: MKL's strict reproducibility mode could not be set (error {rc}): "
                    "ensemble members may differ from their standalone runs in the last bits; "
                    "set MKL_CBWR=AUTO,STRICT in the environment before starting Python",
                    RuntimeWarning, stacklevel=2)
    return mode()
