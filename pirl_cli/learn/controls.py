"""The control box of a continuous-control learner: the product grid of evenly spaced values
over it (:func:`control_grid`: the candidates of TD3-PIRL's grid targets and of a member's
greedy control) and the actor's squash into it (:func:`squash`)."""

from __future__ import annotations

import torch


def control_grid(lo: torch.Tensor, hi: torch.Tensor, levels: int) -> torch.Tensor:
    """The product grid of ``levels`` evenly spaced values per input of the box ``[lo, hi]``
    (ends included): ``[levels^m, m]``, the first input varying slowest."""
    axes = [torch.linspace(float(a), float(b), int(levels), dtype=lo.dtype)
            for a, b in zip(lo.tolist(), hi.tolist(), strict=True)]
    return torch.cartesian_prod(*axes).reshape(-1, len(axes))


def squash(z: torch.Tensor, centre: torch.Tensor, half: torch.Tensor) -> torch.Tensor:
    """The actor's output into the control box: ``u = c + r tanh(z)``."""
    return centre + half * torch.tanh(z)
