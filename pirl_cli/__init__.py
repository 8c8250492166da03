"""pirl: Physics-Informed RL for maximal safety probability estimation."""

from pirl_cli import blas as _blas

# before anything of pirl imports torch: MKL's strict reproducibility mode (pirl_cli/blas.py)
_blas.set_env_default()
_blas.ensure_strict()

__version__ = "0.1.0"
