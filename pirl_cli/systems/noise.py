"""A constant noise matrix for any system: ``sigma: [[...], ...]`` (``n x w``) in its YAML.

Issue 22 item 7: an own-system (or shipped) YAML may give the full constant diffusion matrix
``sigma`` of ``dX = f dt + sigma dW`` instead of the class's scalar. :func:`with_noise_matrix`
gives the built system that matrix: ``diffusion(x, u) = sigma`` for every state and control, the
base class's Euler--Maruyama step (``x + dt f + sqrt(dt) sigma xi``, docs/design.md §1), the
diagonal fast path (``sigma_diag``) where the matrix is square and diagonal, and ``describe()``
recording the matrix (so the DP cache and the checkpoint checks see it). A closed form of the
class assumes its own scalar noise, so the wrapped system has none.

The system keeps its class (a subclass is made once per class, as
:func:`pirl_cli.truth.dp.with_control_grid` does for control grids), so everything else it
defines (drift, sets, evaluation sets, shaping) is unchanged.
"""

from __future__ import annotations

import torch

from pirl_cli.systems.base import System

_CLASSES: dict[type, type] = {}


def noise_matrix_shape(sigma) -> tuple[int, int] | None:
    """``(rows, cols)`` if ``sigma`` is a list of equally long lists of numbers, else None."""
    if not isinstance(sigma, list | tuple) or not sigma:
        return None
    if not all(isinstance(r, list | tuple) for r in sigma):
        return None
    cols = {len(r) for r in sigma}
    if len(cols) != 1:
        raise ValueError(f"system.sigma: the rows of the noise matrix have {sorted(cols)} "
                         f"entries; every row needs the same number (noise_dim)")
    return len(sigma), cols.pop()


def _matrix_class(cls: type) -> type:
    if cls not in _CLASSES:
        def diffusion(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:  # noqa: ARG001
            return self.noise_matrix.to(x).expand(*x.shape[:-1], *self.noise_matrix.shape)

        def sigma_diag(self) -> torch.Tensor | None:
            S = self.noise_matrix
            if S.shape[0] == S.shape[1] and bool((S == torch.diag(torch.diagonal(S))).all()):
                return torch.diagonal(S).clone()
            return None

        def sigma_constant(self) -> torch.Tensor:
            return self.noise_matrix

        def describe(self) -> dict:
            return {**cls.describe(self), "sigma": self.noise_matrix.tolist()}

        _CLASSES[cls] = type(cls.__name__, (cls,), {
            "diffusion": diffusion, "sigma_diag": property(sigma_diag),
            "sigma_constant": property(sigma_constant),
            "describe": describe, "step_euler": System.step_euler,
            "closed_form": System.closed_form, "__module__": cls.__module__,
            "__doc__": f"{cls.__doc__ or cls.__name__} (constant noise matrix sigma)"})
    return _CLASSES[cls]


def with_noise_matrix(system: System, sigma) -> System:
    """``system`` with the constant diffusion matrix ``sigma`` (``state_dim x noise_dim``);
    a one-line ValueError naming ``system.sigma`` for another shape or a non-finite entry."""
    n, w = system.state_dim, system.noise_dim
    try:
        S = torch.as_tensor(sigma, dtype=torch.float64)
    except (TypeError, ValueError, RuntimeError):
        raise ValueError(f"system.sigma: a noise matrix is a list of {n} rows of {w} numbers "
                         f"(state_dim x noise_dim), got {sigma!r}") from None
    if S.ndim != 2 or tuple(S.shape) != (n, w):
        got = " x ".join(map(str, S.shape))
        raise ValueError(f"system.sigma: the noise matrix is {got}, it must be n x w = {n} x {w} "
                         f"(state_dim x noise_dim of {type(system).__name__})")
    if not bool(torch.isfinite(S).all()):
        raise ValueError("system.sigma: the noise matrix has a non-finite entry")
    system.__class__ = _matrix_class(type(system))
    system.noise_matrix = S
    return system
