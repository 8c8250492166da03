"""The Q-network: an ensemble of K independent MLPs ``s = [h, x] -> Q(s, .)`` and its derivatives.

Parameters are stacked along a leading member axis (``W_l: [K, in, out]``, ``b_l: [K, 1, out]``)
so one ``torch.baddbmm`` evaluates all K members at once; member ``k`` is initialised from its
own generator exactly as a standalone (K = 1) network of the same seed would be.

:meth:`EnsembleMLP.jet` computes, in one forward pass, ``Q``, the first directional derivative
``dQ/ds . v`` and the sum of second directional derivatives ``sum_j sigma_j^T (d2Q/ds2) sigma_j``
by forward-mode (Taylor) propagation through the layers: for ``z = a W + b`` and ``y = phi(z)``,

    dy  = phi'(z) dz,                      dz  = da W,
    d2y = phi'(z) d2z + phi''(z) dz^2,     d2z = d2a W.

All tangent rows share the layer's matmul with the primal rows. The result is exact (no finite
differences) and differentiable w.r.t. the weights, so the trace term gets its gradient (DESIGN 6).
No output squashing: a sigmoid would flatten gradients near 0 and 1 (DESIGN 6).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence

import torch
from torch import nn

Activation = tuple[
    Callable[[torch.Tensor], torch.Tensor],  # phi(z)
    Callable[[torch.Tensor, torch.Tensor], tuple[torch.Tensor, torch.Tensor]],  # (z, y) -> d1, d2
]


def _tanh_derivs(z: torch.Tensor, y: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    d1 = 1.0 - y * y
    return d1, -2.0 * y * d1


def _sin_derivs(z: torch.Tensor, y: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    return torch.cos(z), -y


def _softplus_derivs(z: torch.Tensor, y: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    s = torch.sigmoid(z)
    return s, s * (1.0 - s)


ACTIVATIONS: dict[str, Activation] = {
    "tanh": (torch.tanh, _tanh_derivs),
    "sin": (torch.sin, _sin_derivs),
    "softplus": (nn.functional.softplus, _softplus_derivs),
}


class EnsembleMLP(nn.Module):
    """K stacked MLPs ``in_dim -> hidden... -> out_dim`` with one flat parameter tensor.

    All weights and biases of member ``k`` live in row ``k`` of ``theta [K, P]``; layers are views
    of it. One flat tensor makes the optimiser step, the target-network soft update and the
    checkpoint single operations, and lets a target network be just another ``[K, P]`` tensor
    passed to :meth:`forward`.

    Args:
        in_dim: ``1 + state_dim`` (``[h, x]``).
        hidden: hidden layer widths (paper: ``[32, 32, 32]``).
        out_dim: number of actions.
        activation: one of :data:`ACTIVATIONS`.
        generators: one ``torch.Generator`` per member, used for the initialisation.
    """

    def __init__(
        self,
        in_dim: int,
        hidden: Sequence[int],
        out_dim: int,
        activation: str,
        generators: Sequence[torch.Generator],
        dtype: torch.dtype = torch.float32,
    ):
        super().__init__()
        if activation not in ACTIVATIONS:
            raise ValueError(
                f"network.activation={activation!r} is unknown; choose from {sorted(ACTIVATIONS)}"
            )
        self.activation = activation
        self._phi, self._derivs = ACTIVATIONS[activation]
        self.sizes = [int(in_dim), *[int(h) for h in hidden], int(out_dim)]
        self.K = len(generators)
        self._shapes: list[tuple[int, int, int]] = []  # (offset, fan_in, fan_out)
        off = 0
        for fan_in, fan_out in zip(self.sizes[:-1], self.sizes[1:], strict=True):
            self._shapes.append((off, fan_in, fan_out))
            off += fan_in * fan_out + fan_out
        self.num_params = off
        rows = []
        for g in generators:
            parts = []
            for _, fan_in, fan_out in self._shapes:
                # torch.nn.Linear's default init: U(-1/sqrt(fan_in), 1/sqrt(fan_in)) for W and
                # b, drawn per member from that member's generator.
                bound = 1.0 / math.sqrt(fan_in)
                parts.append((torch.rand(fan_in * fan_out, generator=g, dtype=dtype) * 2 - 1)
                             * bound)
                parts.append((torch.rand(fan_out, generator=g, dtype=dtype) * 2 - 1) * bound)
            rows.append(torch.cat(parts))
        self.theta = nn.Parameter(torch.stack(rows))

    @property
    def num_layers(self) -> int:
        return len(self._shapes)

    def layers(self, theta: torch.Tensor | None = None) -> list[tuple[torch.Tensor, torch.Tensor]]:
        """``[(W [K, in, out], b [K, 1, out]), ...]`` as views of ``theta`` (default: own)."""
        th = self.theta if theta is None else theta
        K = th.shape[0]
        out = []
        for off, fi, fo in self._shapes:
            w = th[:, off:off + fi * fo].view(K, fi, fo)
            b = th[:, off + fi * fo:off + fi * fo + fo].view(K, 1, fo)
            out.append((w, b))
        return out

    def forward(self, s: torch.Tensor, theta: torch.Tensor | None = None) -> torch.Tensor:
        """``Q(s, .)`` for ``s [K, B, in_dim]`` -> ``[K, B, out_dim]`` (``theta`` default: own)."""
        a = s
        layers = self.layers(theta)
        last = len(layers) - 1
        for i, (w, b) in enumerate(layers):
            a = torch.baddbmm(b, a, w)
            if i < last:
                a = self._phi(a)
        return a

    def jet(
        self,
        s_extra: torch.Tensor,
        s: torch.Tensor,
        v: torch.Tensor,
        dirs: torch.Tensor,
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """One pass for the PINN residual.

        Args:
            s_extra: ``[K, E, d]`` points where only ``Q`` is wanted (data and boundary batches).
            s: ``[K, B, d]`` collocation points.
            v: ``[K, B, d]`` first-order direction per point (``f~(s, a*)``).
            dirs: ``[K, B, w, d]`` second-order directions (columns of ``sigma~(s, a*)``).

        Returns:
            ``(Q(s_extra), Q(s), dQ/ds . v, sum_j dirs_j^T d2Q/ds2 dirs_j)``, each ``[K, *, A]``.
        """
        K, E, d = s_extra.shape
        B = s.shape[1]
        w = dirs.shape[2]
        # first-order tangents: v then the w directions; second-order: the w directions.
        t1 = torch.cat((v.unsqueeze(2), dirs), dim=2).reshape(K, B * (1 + w), d)
        n_1, n_2 = B * (1 + w), B * w
        # The input's second-order tangent is 0, so the first layer has no second-order rows.
        # torch.split (not slicing) keeps the backward pass one cat instead of zero-fills.
        rows = torch.cat((s_extra, s, t1), dim=1)
        layers = self.layers()
        last = len(layers) - 1
        for i, (wt, b) in enumerate(layers):
            z = torch.bmm(rows, wt)
            h = z.shape[-1]
            if i == 0:
                zp, z1 = z.split((E + B, n_1), dim=1)
            else:
                zp, z1, z2 = z.split((E + B, n_1, n_2), dim=1)
            zp = zp + b
            if i == last:
                out_p, out_1 = zp, z1
                out_2 = z2
                break
            y = self._phi(zp)
            d1, d2 = self._derivs(zp, y)
            d1c = d1.split((E, B), dim=1)[1].unsqueeze(2)  # [K, B, 1, H] at collocation points
            d2c = d2.split((E, B), dim=1)[1].unsqueeze(2)
            z1 = z1.view(K, B, 1 + w, h)
            a1 = d1c * z1
            a2 = d2c * z1.split((1, w), dim=2)[1].square()
            if i > 0:
                a2 = a2 + d1c * z2.view(K, B, w, h)
            rows = torch.cat((y, a1.view(K, n_1, h), a2.view(K, n_2, h)), dim=1)
        A = out_p.shape[-1]
        q_extra, q = out_p.split((E, B), dim=1)
        o1 = out_1.view(K, B, 1 + w, A)
        o2 = out_2.view(K, B, w, A)
        return q_extra, q, o1[:, :, 0], o2.sum(dim=2)
