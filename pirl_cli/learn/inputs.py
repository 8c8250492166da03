"""The networks' input map: affine normalisation and the periodic (cos, sin) encoding.

Input normalisation (``network.normalize_inputs``, :class:`InputMap`): the network sees
``s' = (s - c) * r`` (``c`` the centre, ``r = 2 / width`` of the sampling box, so ``s'`` spans
``[-1, 1]`` per coordinate). The map is folded into the first layer, ``W_0' = diag(r) W_0``,
``b_0' = b_0 - c W_0'``, so every path (forward, the jet, the workspace) runs unchanged on raw
``s`` and raw tangents: a tangent row has no bias, so it gets ``t W_0' = (t r) W_0``, exactly the
chain rule of ``s -> s'``. The parameters stay ``(W_0, b_0)``; the workspace's reverse pass maps
its gradients back: ``dL/dW_0 = diag(r) (dL/dW_0' - c^T dL/db_0')``, ``dL/db_0 = dL/db_0'``.

Periodic inputs (``network.periodic_inputs``, issue 20 item 2; :attr:`InputMap.periodic`): an
input ``s_c`` that is an angle (a system's periodic coordinate ``i`` is input ``c = 1 + i`` of
``s = [h, x]``) enters the first layer as ``(cos s_c, sin s_c)``, so ``s_c = -pi`` and ``pi``
are one input. The encoded input is ``e = phi(s) = [s with cos s_c in column c | sin s_c for
each periodic c]`` (width ``d + p``); the affine map, if any, acts on ``e`` with shift 0 and
scale 1 on the cos/sin columns (they are in ``[-1, 1]`` already). ``phi`` is a fixed map (no
parameters), so the jet starts one step earlier, at ``e``: by the chain rule a first-order
tangent ``t`` enters as ``J_phi t`` (``d cos = -sin s_c t_c``, ``d sin = cos s_c t_c``, the other
columns as they are) and the second-order row ``S`` (0 at ``s``: the directions are constant)
as ``sum_j H_phi[t_j, t_j]`` (``-cos s_c t_{j,c}^2``, ``-sin s_c t_{j,c}^2``). The loss gradient is
w.r.t. theta only, so nothing flows back through ``phi``.

The map is data (:class:`InputMap`); :class:`pirl_cli.learn.model.EnsembleMLP` applies it in
every path.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch

Tensor = torch.Tensor


@dataclass(frozen=True)
class InputMap:
    """The affine input map ``s' = (s - shift) * scale`` (per input coordinate).

    Why: the coordinates of a system's state can differ in range by orders of magnitude
    (cart-pole: ``|theta| < 0.21`` against ``|x| < 2.4``), and a coordinate with a small range
    barely moves a tanh unit at the default initialisation. Mapping every coordinate's sampling
    range onto ``[-1, 1]`` is the standard remedy (the network then learns in those units).
    """

    shift: Tensor  # [d]
    scale: Tensor  # [d]
    # input indices seen as (cos, sin) (module docstring; issue 20 item 2): their shift and
    # scale are not used
    periodic: tuple[int, ...] = ()

    @staticmethod
    def from_bounds(lo: Sequence[float], hi: Sequence[float],
                    periodic: Sequence[int] = ()) -> InputMap:
        """The map of the box ``prod_i [lo_i, hi_i]`` onto ``[-1, 1]^d`` (a degenerate side
        keeps scale 1)."""
        lo_t = torch.as_tensor([float(v) for v in lo], dtype=torch.float64)
        hi_t = torch.as_tensor([float(v) for v in hi], dtype=torch.float64)
        width = hi_t - lo_t
        scale = torch.where(width > 0, 2.0 / torch.where(width > 0, width, 1.0), 1.0)
        return InputMap((lo_t + hi_t) / 2, scale, tuple(int(c) for c in periodic))

    @staticmethod
    def identity(d: int, periodic: Sequence[int] = ()) -> InputMap:
        """No affine map (shift 0, scale 1), only the periodic encoding of ``periodic``."""
        return InputMap(torch.zeros(int(d), dtype=torch.float64),
                        torch.ones(int(d), dtype=torch.float64), tuple(int(c) for c in periodic))

    def to(self, dtype: torch.dtype) -> InputMap:
        return InputMap(self.shift.to(dtype), self.scale.to(dtype), self.periodic)

    def encoded(self) -> InputMap | None:
        """The affine part as a map of the encoded input ``[s | sin of the periodic inputs]``
        (shift 0, scale 1 on the cos and sin columns), or None where it is the identity."""
        p = len(self.periodic)
        shift = torch.cat((self.shift, self.shift.new_zeros(p)))
        scale = torch.cat((self.scale, self.scale.new_ones(p)))
        for c in self.periodic:
            shift[c], scale[c] = 0.0, 1.0
        if bool((shift == 0).all()) and bool((scale == 1).all()):
            return None
        return InputMap(shift, scale)

    def fold(self, W: Tensor, b: Tensor) -> tuple[Tensor, Tensor]:
        """``(W' = diag(scale) W, b' = b - shift W')`` for ``W [K, d, h]``, ``b [K, 1, h]``
        (differentiable: autograd gives the parameters' gradients through it)."""
        W_eff = W * self.scale[:, None]
        return W_eff, b - torch.matmul(self.shift, W_eff).unsqueeze(1)


def input_map_for(system, tau: float, control: bool, normalize: bool,
                  periodic: bool) -> InputMap | None:
    """The networks' input map: :func:`pirl_cli.learn.problem.input_bounds` onto ``[-1, 1]``
    when ``normalize`` (``network.normalize_inputs``), the system's periodic coordinates
    (inputs ``1 + i``) as ``(cos, sin)`` when ``periodic`` (``network.periodic_inputs``; a
    system without periodic coordinates: no encoding); None when neither applies."""
    cols = tuple(1 + int(i) for i in (getattr(system, "periodic", ()) or ())) if periodic else ()
    if not normalize:
        return InputMap.identity(1 + system.state_dim + (system.control_dim if control else 0),
                                 cols) if cols else None
    from pirl_cli.learn.problem import input_bounds

    return InputMap.from_bounds(*input_bounds(system, tau, control), cols)


def run_input_map(cfg, system, tau: float, control: bool = False) -> InputMap | None:
    """A run's input map from its config (:func:`input_map_for`; ``network.normalize_inputs``
    and ``network.periodic_inputs``, absent from configs saved before they existed: off)."""
    net = cfg.network
    return input_map_for(system, tau, control, bool(net.get("normalize_inputs", False)),
                         bool(net.get("periodic_inputs", False)))
