"""The Q-network: an ensemble of K independent MLPs ``s = [h, x] -> Q(s, .)`` and its derivatives.

Parameters are stacked along a leading member axis (``W_l: [K, in, out]``, ``b_l: [K, 1, out]``)
so one ``torch.bmm`` evaluates all K members at once; member ``k`` is initialised from its own
generator exactly as a standalone (K = 1) network of the same seed would be.

Derivatives by forward-mode (Taylor) propagation through the layers. For ``z = a W + b`` and
``y = phi(z)``, a first-order tangent ``t`` and the *sum* ``S`` of the second-order tangents of
the directions ``sigma_1..sigma_w``:

    t_z = t_a W,              t_y = phi'(z) t_z,
    S_z = S_a W,              S_y = phi'(z) S_z + phi''(z) sum_j (t_{j,z})^2.

``S`` is linear in itself, so the trace ``sum_j sigma_j^T (d2Q/ds2) sigma_j`` needs one
second-order row per point, not ``w`` (the "forward Laplacian"). All tangent rows share the
layer's matmul with the primal rows. The result is exact (no finite differences).

Two implementations:

- :meth:`EnsembleMLP.jet` -- plain torch ops, differentiable by autograd (the reference path,
  used by :func:`pirl_cli.losses.loss_terms`; both by the tests only).
- :class:`JetWorkspace` -- the training hot path: preallocated row buffers, the greedy forward
  and the PDE jet sharing one buffer, the PDE residual carried as one combined row
  ``c = t_v + S / 2`` per point (``c_y = phi' c_z + phi''/2 sum_j t_j^2``, so the output row is
  ``W_P`` for every action), and a hand-written reverse pass (the adjoints of the recurrences
  above; ``phi'''`` enters through ``d phi''/dz``). It is checked against autograd in
  ``tests/test_derivatives.py``.

No output squashing: a sigmoid would flatten gradients near 0 and 1 (DESIGN 6).

Input normalisation (``network.normalize_inputs``, :class:`InputMap`): the network sees
``s' = (s - c) * r`` (``c`` the centre, ``r = 2 / width`` of the sampling box, so ``s'`` spans
``[-1, 1]`` per coordinate). The map is folded into the first layer, ``W_0' = diag(r) W_0``,
``b_0' = b_0 - c W_0'``, so every path (forward, the jet, the workspace) runs unchanged on raw
``s`` and raw tangents: a tangent row has no bias, so it gets ``t W_0' = (t r) W_0``, exactly the
chain rule of ``s -> s'``. The parameters stay ``(W_0, b_0)``; the workspace's reverse pass maps
its gradients back: ``dL/dW_0 = diag(r) (dL/dW_0' - c^T dL/db_0')``, ``dL/db_0 = dL/db_0'``.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from types import SimpleNamespace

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

    def derivs(self, z: Tensor, y: Tensor) -> tuple[Tensor, Tensor]:
        d1 = self.d1(z, y)
        return d1, self.d2(z, y, d1)


# A network with one output (an actor-critic's Q([h, x, a]), an actor of one control input) gets
# a spare output that no loss reads (so its weights never move). It was added when a member of a
# TD3 ensemble differed from its standalone run with one output column; the cause was MKL's
# alignment-dependent rounding (pirl_cli/blas.py), which strict mode and the aligned buffers
# below now remove. It is kept so that runs and checkpoints keep their layout.
MIN_OUTPUTS = 2


def padded_outputs(n: int) -> int:
    """The output width of a network with ``n`` outputs that are read (see MIN_OUTPUTS)."""
    return max(int(n), MIN_OUTPUTS)


# Every member's block of a batched buffer starts on a multiple of ALIGN elements (64 bytes in
# float32), as a standalone run's block (offset 0) does: the row counts of the workspace's buffers,
# of the batches through :meth:`EnsembleMLP.forward`, and the flat parameter layout are padded to
# it (the padding is zeros, never read; outputs are trimmed). Why: MKL without its strict mode
# rounds by the output pointer's alignment (pirl_cli/blas.py), and an elementwise op takes its
# vector body or its scalar tail by an element's position (torch's sigmoid and softplus differ
# between the two in the last bit); so member k's bits must not depend on where its block starts.
ALIGN = 16


def aligned(n: int) -> int:
    """``n`` rounded up to a multiple of :data:`ALIGN`."""
    return -(-int(n) // ALIGN) * ALIGN


def pad_rows(s: Tensor) -> Tensor:
    """``s [K, B, d]`` with zero rows appended up to ``aligned(B)`` rows (``s`` itself when
    ``B`` is aligned)."""
    K, B, d = s.shape
    if B % ALIGN == 0:
        return s
    return torch.cat((s, s.new_zeros(K, aligned(B) - B, d)), dim=1)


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

    @staticmethod
    def from_bounds(lo: Sequence[float], hi: Sequence[float]) -> InputMap:
        """The map of the box ``prod_i [lo_i, hi_i]`` onto ``[-1, 1]^d`` (a degenerate side
        keeps scale 1)."""
        lo_t = torch.as_tensor([float(v) for v in lo], dtype=torch.float64)
        hi_t = torch.as_tensor([float(v) for v in hi], dtype=torch.float64)
        width = hi_t - lo_t
        scale = torch.where(width > 0, 2.0 / torch.where(width > 0, width, 1.0), 1.0)
        return InputMap((lo_t + hi_t) / 2, scale)

    def to(self, dtype: torch.dtype) -> InputMap:
        return InputMap(self.shift.to(dtype), self.scale.to(dtype))

    def fold(self, W: Tensor, b: Tensor) -> tuple[Tensor, Tensor]:
        """``(W' = diag(scale) W, b' = b - shift W')`` for ``W [K, d, h]``, ``b [K, 1, h]``
        (differentiable: autograd gives the parameters' gradients through it)."""
        W_eff = W * self.scale[:, None]
        return W_eff, b - torch.matmul(self.shift, W_eff).unsqueeze(1)

ACTIVATIONS: dict[str, Activation] = {
    # tanh' = 1 - y^2, tanh'' = -2 y tanh', tanh''' = tanh' (4 - 6 tanh')
    "tanh": Activation(torch.tanh, lambda z, y: 1.0 - y * y, lambda z, y, d1: -2.0 * y * d1,
                       lambda z, y, d1, d2: d1 * (4.0 - 6.0 * d1)),
    "sin": Activation(torch.sin, lambda z, y: torch.cos(z), lambda z, y, d1: -y,
                      lambda z, y, d1, d2: -d1),
    # softplus' = sigmoid, softplus'' = s (1 - s), softplus''' = s (1 - s) (1 - 2 s)
    "softplus": Activation(nn.functional.softplus, lambda z, y: torch.sigmoid(z),
                           lambda z, y, d1: d1 * (1.0 - d1),
                           lambda z, y, d1, d2: d2 * (1.0 - 2.0 * d1)),
}


def run_input_map(cfg, system, tau: float, control: bool = False) -> InputMap | None:
    """A run's input map: :func:`pirl_cli.problem.input_bounds` onto ``[-1, 1]`` when
    ``network.normalize_inputs`` (absent from configs saved before it existed: off), else
    None."""
    if not bool(cfg.network.get("normalize_inputs", False)):
        return None
    from .problem import input_bounds

    return InputMap.from_bounds(*input_bounds(system, tau, control))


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
        input_map: the affine map folded into the first layer (None: inputs as they are).
    """

    def __init__(
        self,
        in_dim: int,
        hidden: Sequence[int],
        out_dim: int,
        activation: str,
        generators: Sequence[torch.Generator],
        dtype: torch.dtype = torch.float32,
        input_map: InputMap | None = None,
    ):
        super().__init__()
        if input_map is not None and tuple(input_map.shift.shape) != (int(in_dim),):
            raise ValueError(f"the input map has {tuple(input_map.shift.shape)} coordinates, "
                             f"the network {in_dim}")
        self.input_map = None if input_map is None else input_map.to(dtype)
        if activation not in ACTIVATIONS:
            raise ValueError(
                f"network.activation={activation!r} is unknown; choose from {sorted(ACTIVATIONS)}"
            )
        self.activation = activation
        self.act = ACTIVATIONS[activation]
        self._phi = self.act.phi
        self.sizes = [int(in_dim), *[int(h) for h in hidden], int(out_dim)]
        self.K = len(generators)
        # layer l: W_l at theta[:, off : off + fan_in fan_out], b_l at theta[:, off_b : off_b +
        # fan_out]; every part starts on a multiple of ALIGN (zeros between parts, never read)
        self._shapes: list[tuple[int, int, int]] = []  # (offset of W, fan_in, fan_out)
        self._bias_offsets: list[int] = []
        off = 0
        for fan_in, fan_out in zip(self.sizes[:-1], self.sizes[1:], strict=True):
            self._shapes.append((off, fan_in, fan_out))
            self._bias_offsets.append(aligned(off + fan_in * fan_out))
            off = aligned(self._bias_offsets[-1] + fan_out)
        self.num_params = off
        # the layout of checkpoints written before the padding: the parts back to back
        self.dense_params = sum(fi * fo + fo for _, fi, fo in self._shapes)
        theta = torch.zeros(self.K, self.num_params, dtype=dtype)
        for k, g in enumerate(generators):
            for (off, fan_in, fan_out), off_b in zip(self._shapes, self._bias_offsets,
                                                     strict=True):
                # torch.nn.Linear's default init: U(-1/sqrt(fan_in), 1/sqrt(fan_in)) for W and
                # b, drawn per member from that member's generator.
                bound = 1.0 / math.sqrt(fan_in)
                theta[k, off:off + fan_in * fan_out] = (
                    torch.rand(fan_in * fan_out, generator=g, dtype=dtype) * 2 - 1) * bound
                theta[k, off_b:off_b + fan_out] = (
                    torch.rand(fan_out, generator=g, dtype=dtype) * 2 - 1) * bound
        self.theta = nn.Parameter(theta)

    @property
    def num_layers(self) -> int:
        return len(self._shapes)

    def layers(self, theta: Tensor | None = None) -> list[tuple[Tensor, Tensor]]:
        """``[(W [K, in, out], b [K, 1, out]), ...]`` as views of ``theta`` (default: own)."""
        th = self.theta if theta is None else theta
        K = th.shape[0]
        out = []
        for (off, fi, fo), off_b in zip(self._shapes, self._bias_offsets, strict=True):
            w = th[:, off:off + fi * fo].view(K, fi, fo)
            b = th[:, off_b:off_b + fo].view(K, 1, fo)
            out.append((w, b))
        return out

    def from_dense(self, flat: Tensor) -> Tensor:
        """A flat ``[K, P]`` array of a checkpoint (a target network, Adam's moments) in this
        network's layout: as it is if it has :attr:`num_params` columns; scattered into the
        aligned layout if it has the back-to-back layout of checkpoints written before the
        padding (:attr:`dense_params` columns); ValueError otherwise."""
        flat = torch.as_tensor(flat)
        if flat.shape[-1] == self.num_params:
            return flat
        if flat.shape[-1] != self.dense_params:
            raise ValueError(f"a flat parameter array has {flat.shape[-1]} columns, the network "
                             f"needs {self.num_params}")
        out = flat.new_zeros(*flat.shape[:-1], self.num_params)
        src = 0
        for (off, fi, fo), off_b in zip(self._shapes, self._bias_offsets, strict=True):
            out[..., off:off + fi * fo] = flat[..., src:src + fi * fo]
            out[..., off_b:off_b + fo] = flat[..., src + fi * fo:src + fi * fo + fo]
            src += fi * fo + fo
        return out

    def effective_layers(self, theta: Tensor | None = None) -> list[tuple[Tensor, Tensor]]:
        """:meth:`layers` with the input map folded into the first (a computed pair, not a view,
        when there is a map; plain views otherwise): what the network applies to raw inputs."""
        layers = self.layers(theta)
        if self.input_map is not None:
            layers[0] = self.input_map.fold(*layers[0])
        return layers

    def forward(self, s: Tensor, theta: Tensor | None = None) -> Tensor:
        """``Q(s, .)`` for ``s [K, B, in_dim]`` -> ``[K, B, out_dim]`` (``theta`` default: own).

        The batch is padded to ``aligned(B)`` rows and trimmed (see :data:`ALIGN`)."""
        B = s.shape[1]
        a = pad_rows(s)
        layers = self.effective_layers(theta)
        last = len(layers) - 1
        for i, (w, b) in enumerate(layers):
            a = torch.baddbmm(b, a, w)
            if i < last:
                a = self._phi(a)
        return a if a.shape[1] == B else a[:, :B]

    def jet(
        self,
        s_extra: Tensor,
        s: Tensor,
        v: Tensor,
        dirs: Tensor,
    ) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """One pass for the PINN residual (autograd-differentiable reference implementation,
        used by the tests only: training runs :class:`JetWorkspace`, pinned to this).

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
        P = E + B
        # rows: primal (E + B) | t_v (B) | t_j (B w) | S (B, from layer 1 on: its input is 0)
        rows = torch.cat((s_extra, s, v, dirs.reshape(K, B * w, d)), dim=1)
        layers = self.effective_layers()
        last = len(layers) - 1
        for i, (wt, b) in enumerate(layers):
            z = torch.bmm(rows, wt)
            h = z.shape[-1]
            if i == 0:
                zp, zv, zt = z.split((P, B, B * w), dim=1)
                zs = None
            else:
                zp, zv, zt, zs = z.split((P, B, B * w, B), dim=1)
            zp = zp + b
            if i == last:
                break
            y = self._phi(zp)
            d1, d2 = self.act.derivs(zp, y)
            dphi_c, d2c = d1[:, E:], d2[:, E:]
            zt4 = zt.view(K, B, w, h)
            ys = d2c * zt4.square().sum(dim=2)
            if zs is not None:
                ys = ys + dphi_c * zs
            rows = torch.cat((y, dphi_c * zv, (dphi_c.unsqueeze(2) * zt4).view(K, B * w, h), ys),
                             dim=1)
        q_extra, q = zp.split((E, B), dim=1)
        if zs is None:  # a network without hidden layers is linear: no second derivative
            zs = torch.zeros_like(zv)
        return q_extra, q, zv, zs

    def workspace(self, n_B: int, n_P: int, n_D: int, noise_dim: int,
                  with_pde: bool = True) -> JetWorkspace:
        """The buffers of the hand-written training pass for batches of these sizes."""
        return JetWorkspace(self, n_B, n_P, n_D, noise_dim, with_pde)


class JetWorkspace:
    """Preallocated buffers and a hand-written forward/reverse pass for one training update.

    Rows of every layer's input buffer ``acts[i] [K, R, width]``::

        [ S_B (n_B) | S_P (n_P) | s_env (1) | 0 | S_D (n_D) | t_j (w * n_P) | c (n_P) | 0 ]
          '------------ greedy rows (G) -------'               '--- PDE tangent rows ---'
          '---------------------- primal rows ---------'

    The zero rows ``0`` pad ``G`` and ``R - G`` to multiples of :data:`ALIGN`, so that every
    member's block of every buffer (``[K, G, h]``, ``[K, R - G, h]``, ``[K, R, h]``) starts on
    an aligned element, as a standalone run's does; they stay zero in the inputs, get no
    gradient, and contribute exact zeros to the weight gradients.

    :meth:`greedy` runs the primal rows of ``S_B``, ``S_P`` and the environment state (no
    gradient; their activations are kept), :meth:`jet` then runs only the remaining rows
    (``S_D`` and the tangents, which need the greedy ``a*`` through ``f~`` and ``sigma~``), and
    :meth:`backward` returns ``d loss / d theta`` for output gradients given on the ``S_B``,
    ``S_D`` and ``c`` rows. ``t_j`` are the first-order tangents along the columns of
    ``sigma~(s, a*)`` (direction-major: row ``j n_P + l``) and ``c = t_v + S/2`` the combined row
    whose output is ``W_P = dQ/ds . f~ + 1/2 sum_j sigma~_j^T d2Q/ds2 sigma~_j`` for every
    action. Without the PDE term (``with_pde=False``) there are no tangent rows and ``S_P`` is
    not evaluated.

    Inputs are written into the views :attr:`s_BP`, :attr:`s_env`, :attr:`s_D`, :attr:`dirs`
    (``[K, n_P, w, d]``, rows of ``sigma~^T``) and :attr:`v` (``[K, n_P, d]``, ``f~``).

    The buffers of layer ``i`` (``z = a W + b``, ``y = phi(z)``; tangent rows carry no bias:
    ``t_z = t_a W``), as fields of ``layer_views[i]``::

        in_greedy, in_rest    acts[i][:, :G], acts[i][:, G:]: the rows a of the two passes
        z_greedy              z of the greedy rows (zg[i], [K, G, h])
        z_rest                z of the other rows (zj[i], [K, R - G, h]); its views:
          z_data                z of S_D (the bias added in place)
          z_tangents            t_{j,z} = t_{j,a} W, [K, w, n_P, h] (z_tangent[j]: one j)
          z_c                   c_z = c_a W (c = t_v + S / 2, the residual's combined row)
          residual_out          the last layer's c rows: W_P for every action
        y_greedy, y_data      phi(z) of the greedy / data rows (layer i + 1's input)
        dphi                  phi'(z) on the primal rows; dphi_colloc on S_P
                              (dphi_colloc_rows: broadcast over the w + 1 tangent rows)
        e_colloc              phi''(z) / d2_scale on S_P (tanh: e = y phi', phi'' = -2 e)
        t_sq_sum              sum_j t_{j,z}^2
        phi3_t_sq             phi'''(z) / 2 * sum_j t_{j,z}^2 (for the reverse pass)
        y_tangents_c          t_{j,y} = phi' t_{j,z} and the c rows, written for layer i + 1
        y_c                   c_y = phi' c_z + phi'' / 2 sum_j t_{j,z}^2
      reverse (dL/d of each, in the same row layout):
        g_z, g_z_primal       dL/dz on all rows, on the primal rows
        g_z_colloc, g_z_c     dL/dz on S_P, dL/dc_z
        g_z_tangents(_c)      dL/dt_{j,z} (and the c rows)
        g_y_primal, g_y_c,    dL/dy, dL/dc_y, dL/dt_{j,y}: views of gin[i + 1]
          g_y_tangents_c
        g_dphi                sum_j t_{j,z} g_{t_j,y} + c_z g_{c,y} (the coefficient of phi'')
        e_g_y_c               e g_{c,y};  tc_product: t_z * g_{t,y} elementwise
        g_W, g_b              dL/dW, dL/db of the layer (contiguous; joined into grad)

    The plain implementation of the same mathematics is :meth:`EnsembleMLP.jet` (autograd on
    torch ops); ``tests/test_derivatives.py`` pins this one to it and to ``torch.func``.

    Why it looks like this (CPU, small tensors, so the cost is per operation): every buffer and
    every view into it is made once; pre-activations of the greedy rows (``zg``) and of the others
    (``zj``) live in separate contiguous buffers because ``torch.bmm`` into a non-contiguous
    ``out`` falls back to one matmul per member; elementwise ops write rows that are contiguous
    (a row stride makes them 2-4x slower); large temporaries are reused (a fresh one is a fresh
    ``mmap``).
    """

    def __init__(self, model: EnsembleMLP, n_B: int, n_P: int, n_D: int, noise_dim: int,
                 with_pde: bool = True):
        self.model = model
        self.act = model.act
        self._tanh = model.activation == "tanh"
        # phi'' is stored as d2_scale * e (tanh: e = y phi', phi'' = -2 e)
        self._d2_scale = -2.0 if self._tanh else 1.0
        K, d = model.K, model.sizes[0]
        dtype = model.theta.dtype
        w = int(noise_dim)
        self.K, self.d, self.w = K, d, w
        nc = int(n_P) if with_pde else 0
        self.n_B, self.n_D, self.nc = int(n_B), int(n_D), nc
        self.with_pde = with_pde
        p0, p1 = self.n_B, self.n_B + nc  # collocation primal rows
        E = p1  # the environment state's row
        # greedy rows [S_B | S_P | s_env | zero rows up to a multiple of ALIGN]
        G = aligned(E + 1)
        D0, D1 = G, G + self.n_D  # data rows; primal rows end at D1
        T0, T1 = D1, D1 + nc * w
        C0 = T1
        C1 = C0 + nc
        R = G + aligned(C1 - G)  # [... | c | zero rows up to a multiple of ALIGN after G]
        self.p0, self.p1, self.E, self.G, self.D0, self.D1 = p0, p1, E, G, D0, D1
        self.T0, self.T1, self.C0, self.C1, self.R = T0, T1, C0, C1, R
        widths = model.sizes
        L = len(widths) - 1
        z = lambda *s: torch.zeros(*s, dtype=dtype)  # noqa: E731
        pool: dict[tuple, Tensor] = {}

        def shared(*key):  # one buffer per key: temporaries that layers can share
            if key not in pool:
                pool[key] = z(*key[1:])
            return pool[key]

        self.acts = [z(K, R, h) for h in widths[:-1]]
        # greedy pre-activations: only tanh's derivatives need no z, so its layers share one
        self.zg = [shared("zg", K, G, h) if self._tanh and i < L - 1 else z(K, G, h)
                   for i, h in enumerate(widths[1:])]
        self.zj = [z(K, R - G, h) for h in widths[1:]]
        # d loss / d acts[i] (i >= 1); preallocated: a fresh tensor this size is a fresh mmap.
        # d loss / d z of layer i is computed in place in the buffer of d loss / d acts[i + 1];
        # two buffers (per width) in turn suffice.
        self.gin = [None] + [shared(f"gin{i % 2}", K, R, h) for i, h in enumerate(widths[1:-1],
                                                                                  start=1)]
        self.gz = [*self.gin[1:], z(K, R, widths[-1])]
        self.grad = z(K, model.num_params)
        # d loss / d (W_l, b_l) in contiguous buffers (bmm into a strided out is slow), joined
        # into grad in theta's layout with zero blocks where theta has its alignment padding
        gparts, gflat, end = [], [], 0
        for (off, fi, fo), off_b in zip(model._shapes, model._bias_offsets, strict=True):
            for start, part in ((off, z(K, fi, fo)), (off_b, z(K, fo))):
                if start > end:
                    gflat.append(z(K, start - end))
                gparts.append(part)
                gflat.append(part.view(K, -1))
                end = start + gflat[-1].shape[1]
        if model.num_params > end:
            gflat.append(z(K, model.num_params - end))
        self._gparts = gparts
        self._gflat = gflat
        self._gW_last_t = z(K, widths[-1], widths[-2])

        self.layer_views = []
        for i in range(L):
            h = widths[i + 1]
            Z, zg, gz = self.zj[i], self.zg[i], self.gz[i]
            lv = SimpleNamespace(
                width=h, in_greedy=self.acts[i][:, :G], in_rest=self.acts[i][:, G:],
                z_greedy=zg, z_rest=Z, z_data=Z[:, :self.n_D], residual_out=Z[:, C0 - G:C1 - G],
                in_transposed=self.acts[i].transpose(1, 2), g_z=gz, g_z_primal=gz[:, :D1],
                g_W=gparts[2 * i], g_b=gparts[2 * i + 1])
            if i < L - 1:
                nxt, gin = self.acts[i + 1], self.gin[i + 1]
                d1 = z(K, D1, h)
                lv.y_greedy, lv.y_data, lv.y_primal = nxt[:, :G], nxt[:, G:D1], nxt[:, :D1]
                lv.dphi = d1
                lv.g_y_primal = gin[:, :D1]
                if nc:
                    lv.y_colloc, lv.z_colloc = nxt[:, p0:p1], zg[:, p0:p1]
                    lv.dphi_colloc = d1[:, p0:p1]
                    lv.dphi_colloc_rows = lv.dphi_colloc.unsqueeze(1)
                    lv.e_colloc, lv.phi3_t_sq = z(K, nc, h), z(K, nc, h)
                    lv.t_sq_sum = shared("t_sq_sum", K, nc, h)
                    # the t_j and c rows together: [K, w + 1, n_P, h]
                    lv.z_tangents_c = Z[:, T0 - G:C1 - G].view(K, w + 1, nc, h)
                    lv.z_tangents = lv.z_tangents_c[:, :w]
                    lv.z_tangent = [lv.z_tangents[:, j] for j in range(w)]
                    lv.z_c = Z[:, C0 - G:C1 - G]
                    lv.y_tangents_c = nxt[:, T0:C1].view(K, w + 1, nc, h)
                    lv.y_c = nxt[:, C0:C1]
                    lv.g_y_tangents_c = gin[:, T0:C1].view(K, w + 1, nc, h)
                    lv.g_y_c = gin[:, C0:C1]
                    lv.g_z_colloc, lv.g_z_c = gz[:, p0:p1], gz[:, C0:C1]
                    lv.g_z_tangents_c = gz[:, T0:C1].view(K, w + 1, nc, h)
                    lv.g_z_tangents = lv.g_z_tangents_c[:, :w]
                    lv.e_g_y_c, lv.g_dphi = shared("eg", K, nc, h), shared("g_dphi", K, nc, h)
                    lv.e_g_y_c_rows = lv.e_g_y_c.unsqueeze(1)
                    lv.tc_product = shared("prod", K, w + 1, nc, h)

            self.layer_views.append(lv)
        gl = self.gz[-1]
        self._g_out = (gl[:, :self.n_B], gl[:, D0:D1], gl[:, C0:C1])
        a0 = self.acts[0]
        self.s_BP = a0[:, :E]
        self.s_env = a0[:, E]
        self.s_D = a0[:, D0:D1]
        self.dirs = a0[:, T0:T1].view(K, w, nc, d).transpose(1, 2)
        self.v = a0[:, C0:C1]
        self._one = torch.ones((), dtype=dtype)
        self._two = torch.full((), 2.0, dtype=dtype)
        self._zero = torch.zeros((), dtype=dtype)
        self._layers_src, self._layers = None, None
        imap = model.input_map
        if imap is not None:  # the folded first layer, refreshed from theta by greedy()
            h1 = widths[1]
            self._W0 = z(K, d, h1)
            self._b0 = z(K, 1, h1)
            self._scale_col = imap.scale.view(1, d, 1)
            self._neg_shift_row = (-imap.shift).view(1, 1, d).expand(K, 1, d)
            self._neg_shift_col = (-imap.shift).view(1, d, 1)
        self._q_greedy = self.zg[-1][:, :E + 1]
        self.a_greedy = torch.zeros(K, E + 1, dtype=torch.long)
        self.a_B, self.a_P, self.a_env = (self.a_greedy[:, :p0], self.a_greedy[:, p0:p1],
                                          self.a_greedy[:, E])
        self._unsq = {id(t): (t, t.unsqueeze(-1)) for t in (self.a_B, self.a_P)}


    def unsq(self, t: Tensor) -> Tensor:
        """``t.unsqueeze(-1)``, from a cache for the workspace's own action buffers."""
        if t.dim() == 3:
            return t
        u = self._unsq.get(id(t))
        if u is not None and u[0] is t:
            return u[1]
        return t.unsqueeze(-1)

    def greedy_actions(self, q: Tensor) -> Tensor:
        """``argmax_a q`` into the workspace's buffer ``[K, E + 1]`` (views: ``a_B``, ``a_P``,
        ``a_env``)."""
        return torch.argmax(q, dim=-1, out=self.a_greedy)

    def _layer_views(self, theta: Tensor, fold: bool = False
                     ) -> list[tuple[Tensor, Tensor, Tensor]]:
        """``[(W [K, in, out], b [K, 1, out], W^T), ...]`` as views of ``theta`` (cached; of
        ``theta.detach()``: the pass is hand-written, autograd is never involved, so no
        ``no_grad`` context is needed). With an input map, layer 0 is the folded copy,
        recomputed when ``fold`` (:meth:`greedy`, the first pass of an update: theta moves in
        place between updates) or when ``theta`` is a different tensor; :meth:`jet` and
        :meth:`backward` follow :meth:`greedy` at the same ``theta`` and reuse it."""
        new_src = theta is not self._layers_src
        if new_src:
            views = self.model.layers(theta.detach())
            self._layers = [(W, b, W.transpose(1, 2)) for W, b in views]
            self._layers_src = theta
            if self.model.input_map is not None:
                self._raw0 = self._layers[0]
                self._layers[0] = (self._W0, self._b0, self._W0.transpose(1, 2))
        if self.model.input_map is not None and (fold or new_src):
            W, b, _ = self._raw0
            torch.mul(W, self._scale_col, out=self._W0)
            torch.baddbmm(b, self._neg_shift_row, self._W0, out=self._b0)
        return self._layers

    # -- forward ----------------------------------------------------------------------------
    def greedy(self, theta: Tensor) -> Tensor:
        """``Q`` at the greedy rows ``[S_B | S_P | s_env]``: ``[K, E + 1, A]`` (a view of the
        output buffer without its zero rows)."""
        layers = self._layer_views(theta, fold=True)
        last = len(layers) - 1
        for i, (W, b, _) in enumerate(layers):
            lv = self.layer_views[i]
            torch.baddbmm(b, lv.in_greedy, W, out=lv.z_greedy)
            if i < last:
                if self._tanh:
                    torch.tanh(lv.z_greedy, out=lv.y_greedy)
                else:
                    lv.y_greedy.copy_(self.act.phi(lv.z_greedy))
        return self._q_greedy

    def jet(self, theta: Tensor) -> tuple[Tensor, Tensor]:
        """After :meth:`greedy` at the same ``theta``: ``(Q(S_D) [K, n_D, A], W_P [K, n_P, A])``.

        ``W_P`` is the PDE residual for every action (select ``a*`` afterwards).
        """
        G, nc, w = self.G, self.nc, self.w
        act, sc = self.act, self._d2_scale
        layers = self._layer_views(theta)
        last = len(layers) - 1
        for i, (W, b, _) in enumerate(layers):
            lv = self.layer_views[i]
            torch.bmm(lv.in_rest, W, out=lv.z_rest)
            lv.z_data += b
            if i == last:
                return lv.z_data, lv.residual_out
            if self._tanh:
                torch.tanh(lv.z_data, out=lv.y_data)
                torch.addcmul(self._one, lv.y_primal, lv.y_primal, value=-1.0, out=lv.dphi)
            else:
                lv.y_data.copy_(act.phi(lv.z_data))
                lv.dphi[:, :G] = act.d1(lv.z_greedy, lv.y_primal[:, :G])
                lv.dphi[:, G:] = act.d1(lv.z_data, lv.y_primal[:, G:])
            if not nc:
                continue
            dphi_c, e, t_sq_sum, phi3_t_sq = lv.dphi_colloc, lv.e_colloc, lv.t_sq_sum, lv.phi3_t_sq
            if self._tanh:
                torch.mul(lv.y_colloc, dphi_c, out=e)
            else:
                e.copy_(act.d2(lv.z_colloc, lv.y_colloc, dphi_c))
            # t_y = phi' t_z;  c_y = phi' c_z + phi''/2 sum_j t_{j,z}^2  (the output layer
            # needs no t_y: its W_P row is linear in c)
            if i == last - 1:
                torch.mul(dphi_c, lv.z_c, out=lv.y_c)
            else:
                torch.mul(lv.dphi_colloc_rows, lv.z_tangents_c, out=lv.y_tangents_c)
            torch.mul(lv.z_tangent[0], lv.z_tangent[0], out=t_sq_sum)
            for j in range(1, w):
                t_sq_sum.addcmul_(lv.z_tangent[j], lv.z_tangent[j])
            lv.y_c.addcmul_(e, t_sq_sum, value=0.5 * sc)
            # for the reverse pass: (phi''' / 2) * sum_j t_j^2
            if self._tanh:  # phi'''/2 = phi' (2 - 3 phi')
                torch.add(self._two, dphi_c, alpha=-3.0, out=phi3_t_sq)
                phi3_t_sq.mul_(dphi_c).mul_(t_sq_sum)
            else:
                torch.mul(act.d3(lv.z_colloc, lv.y_colloc, dphi_c, e), t_sq_sum, out=phi3_t_sq)
                phi3_t_sq.mul_(0.5)
        raise AssertionError("unreachable")

    # -- reverse ----------------------------------------------------------------------------
    def backward(self, theta: Tensor, a_B: Tensor | None, g_B: Tensor, a_D: Tensor, g_D: Tensor,
                 a_P: Tensor | None = None, g_P: Tensor | None = None) -> Tensor:
        """``d loss / d theta [K, P]`` (a buffer, overwritten on the next call).

        ``g_B [K, n_B]``, ``g_D [K, n_D]``, ``g_P [K, n_P]``: the loss gradient w.r.t.
        ``Q(S_B)[a_B]``, ``Q(S_D)[a_D]`` and ``W_P[a_P]`` (each may also be given as
        ``[K, n, 1]``). ``a_B=None``: ``g_B [K, n_B, A]`` is the gradient w.r.t. every output
        ``Q(S_B)``.
        """
        nc, sc = self.nc, self._d2_scale
        layers = self._layer_views(theta)
        last = len(layers) - 1
        self.gz[last].zero_()
        oB, oD, oP = self._g_out
        if a_B is None:
            oB.copy_(g_B)
        else:
            oB.scatter_(2, self.unsq(a_B), self.unsq(g_B))
        oD.scatter_(2, self.unsq(a_D), self.unsq(g_D))
        if nc:
            oP.scatter_(2, self.unsq(a_P), self.unsq(g_P))
        for i in range(last, -1, -1):
            _, _, WT = layers[i]
            lv = self.layer_views[i]
            if i < last:
                # in place: gz is the buffer of g_in (each g_* is read before it is overwritten)
                if nc:
                    # adjoints of t_y = phi' t_z and c_y = phi' c_z + phi''/2 sum_j t_j^2:
                    # g_tz = phi' g_ty + phi'' t_z g_cy,  g_cz = phi' g_cy,
                    # g_z += phi'' (sum_j t_z g_ty + c_z g_cy) + phi'''/2 sum_j t_j^2 g_cy
                    e, g_y_c, g_dphi = lv.e_colloc, lv.g_y_c, lv.g_dphi
                    torch.mul(e, g_y_c, out=lv.e_g_y_c)
                    top = i == last - 1  # there g_ty = 0: the output does not depend on t
                    if top:
                        torch.mul(lv.z_c, g_y_c, out=g_dphi)
                    else:
                        torch.mul(lv.z_tangents_c, lv.g_y_tangents_c, out=lv.tc_product)
                        torch.sum(lv.tc_product, dim=1, out=g_dphi)
                lv.g_z_primal.mul_(lv.dphi)
                if nc:
                    lv.g_z_colloc.addcmul_(e, g_dphi, value=sc)
                    lv.g_z_colloc.addcmul_(lv.phi3_t_sq, g_y_c)
                    if top:
                        lv.g_z_c.mul_(lv.dphi_colloc)
                        torch.addcmul(self._zero, lv.e_g_y_c_rows, lv.z_tangents, value=sc,
                                      out=lv.g_z_tangents)
                    else:
                        lv.g_z_tangents_c.mul_(lv.dphi_colloc_rows)
                        lv.g_z_tangents.addcmul_(lv.e_g_y_c_rows, lv.z_tangents, value=sc)

            if i == last:  # a narrow output: (G^T A)^T is 3x faster than A^T G here
                torch.bmm(lv.g_z.transpose(1, 2), self.acts[i], out=self._gW_last_t)
                lv.g_W.copy_(self._gW_last_t.transpose(1, 2))
            else:
                torch.bmm(lv.in_transposed, lv.g_z, out=lv.g_W)
            torch.sum(lv.g_z_primal, dim=1, out=lv.g_b)
            if i > 0:
                torch.bmm(lv.g_z, WT, out=self.gin[i])
        if self.model.input_map is not None:
            # back through the fold: dL/dW_0 = diag(scale) (dL/dW_0' - shift^T dL/db_0')
            gW, gb = self.layer_views[0].g_W, self.layer_views[0].g_b
            gW.addcmul_(self._neg_shift_col, gb.unsqueeze(1)).mul_(self._scale_col)
        return torch.cat(self._gflat, dim=1, out=self.grad)



def theta_from_weights(tree: dict, model: EnsembleMLP) -> Tensor:
    """Flatten a checkpoint's ``weights/layer{i}/{W [K, in, out], b [K, out]}`` into
    ``theta [K, P]`` for ``model``'s sizes; ValueError naming the first layer that does not
    fit (a missing one is a KeyError)."""
    import numpy as np

    theta = torch.zeros(model.K, model.num_params, dtype=model.theta.dtype)
    for i, ((off, fi, fo), off_b) in enumerate(zip(model._shapes, model._bias_offsets,
                                                   strict=True)):
        w = torch.as_tensor(np.asarray(tree[f"layer{i}"]["W"]))
        b = torch.as_tensor(np.asarray(tree[f"layer{i}"]["b"]))
        if tuple(w.shape) != (model.K, fi, fo) or tuple(b.shape) != (model.K, fo):
            raise ValueError(f"layer{i} has shapes {tuple(w.shape)} and {tuple(b.shape)}, the "
                             f"network needs [{model.K}, {fi}, {fo}] and [{model.K}, {fo}]")
        theta[:, off:off + fi * fo] = w.reshape(w.shape[0], -1)
        theta[:, off_b:off_b + fo] = b
    if f"layer{len(model._shapes)}" in tree:
        raise ValueError(f"the weights have more layers than the network's "
                         f"{len(model._shapes)}")
    return theta
