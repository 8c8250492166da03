"""The hidden layers' activation functions ``phi`` with the derivatives that the forward-mode jet
needs (:class:`Activation`, by name in :data:`ACTIVATIONS`: ``network.activation``), and the
inference-only form of tanh (:func:`tanh_inplace`) that the simulated policies use."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import torch
from torch import nn

Tensor = torch.Tensor


@dataclass(frozen=True)
class Activation:
    """``phi`` and its first three derivatives, written in terms of ``z`` and ``y = phi(z)``."""

    phi: Callable[[Tensor], Tensor]
    d1: Callable[[Tensor, Tensor], Tensor]  # (z, y) -> phi'(z)
    d2: Callable[[Tensor, Tensor, Tensor], Tensor]  # (z, y, phi') -> phi''(z)
    d3: Callable[[Tensor, Tensor, Tensor, Tensor], Tensor]  # (z, y, phi', phi'') -> phi'''

    # the same function for inference only, faster, overwriting its argument (None: ``phi``);
    # see :func:`tanh_inplace`
    fast: Callable[[Tensor], Tensor] | None = None

    def derivs(self, z: Tensor, y: Tensor) -> tuple[Tensor, Tensor]:
        d1 = self.d1(z, y)
        return d1, self.d2(z, y, d1)


def tanh_inplace(z: Tensor) -> Tensor:
    """``tanh(z) = 2 sigmoid(2 z) - 1``, computed in place in ``z`` (which it returns).

    Why: on the CPU measured (AMD EPYC Zen1, torch 2.13) ``torch.tanh`` takes 3-4.5 ns per
    float32 element and ``torch.sigmoid`` 0.2-0.7 ns, so this form is 5-10x faster, and tanh
    was half the time of a Monte Carlo of a network policy (README "Evaluation speed"). It
    differs from ``torch.tanh`` by at most 1.8e-7 in float32 (absolute, 3 ulp of 1; relative
    accuracy is lost only where ``|tanh z|`` is itself below ~1e-7, where no later layer can see
    it). For inference only (the policies that Monte Carlo simulates): training's forward, jet
    and reverse pass keep ``torch.tanh`` (``tests/test_fast_forward.py``). A whole tanh network
    goes further in :meth:`EnsembleMLP._forward_fast`, which folds the ``2 z`` and the ``2 u -
    1`` into the weights and leaves one sigmoid per hidden layer.
    """
    z.mul_(2.0)
    torch.sigmoid(z, out=z)
    return z.mul_(2.0).sub_(1.0)


ACTIVATIONS: dict[str, Activation] = {
    # tanh' = 1 - y^2, tanh'' = -2 y tanh', tanh''' = tanh' (4 - 6 tanh')
    "tanh": Activation(torch.tanh, lambda z, y: 1.0 - y * y, lambda z, y, d1: -2.0 * y * d1,
                       lambda z, y, d1, d2: d1 * (4.0 - 6.0 * d1), fast=tanh_inplace),
    "sin": Activation(torch.sin, lambda z, y: torch.cos(z), lambda z, y, d1: -y,
                      lambda z, y, d1, d2: -d1),
    # softplus' = sigmoid, softplus'' = s (1 - s), softplus''' = s (1 - s) (1 - 2 s)
    "softplus": Activation(nn.functional.softplus, lambda z, y: torch.sigmoid(z),
                           lambda z, y, d1: d1 * (1.0 - d1),
                           lambda z, y, d1, d2: d2 * (1.0 - 2.0 * d1)),
}
