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

- :meth:`EnsembleMLP.reference_jet` -- plain torch ops, differentiable by autograd (the reference
path,
  used by :func:`pirl_cli.learn.losses.reference_loss_terms`; both by the tests only).
- :class:`pirl_cli.learn.workspace.JetWorkspace` -- the training hot path: preallocated row
  buffers, the greedy forward and the PDE jet sharing one buffer, the PDE residual carried as
  one combined row
  ``c = t_v + S / 2`` per point (``c_y = phi' c_z + phi''/2 sum_j t_j^2``, so the output row is
  ``W_P`` for every action), and a hand-written reverse pass (the adjoints of the recurrences
  above; ``phi'''`` enters through ``d phi''/dz``). It is checked against autograd in
  ``tests/test_derivatives.py``.

No output squashing: a sigmoid would flatten gradients near 0 and 1 (docs/design.md §6).

Input normalisation and periodic inputs: :mod:`pirl_cli.learn.inputs` (the map the first
layer folds in; every path below applies it).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from torch import nn

from pirl_cli.learn import layout
from pirl_cli.learn.activations import ACTIVATIONS, tanh_inplace
from pirl_cli.learn.inputs import InputMap
from pirl_cli.learn.layout import aligned, pad_rows

Tensor = torch.Tensor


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
        # periodic inputs: the first layer sees [s (cos in the periodic columns) | their sin]
        self.periodic = () if input_map is None else tuple(input_map.periodic)
        if len(set(self.periodic)) != len(self.periodic) or not all(
                0 <= c < int(in_dim) for c in self.periodic):
            raise ValueError(f"periodic inputs {self.periodic} are not distinct columns of "
                             f"the network's {in_dim} inputs")
        self.in_dim = int(in_dim)  # the raw input width; sizes[0] the first layer's
        if self.periodic:
            enc = input_map.encoded()
            self.input_map = None if enc is None else enc.to(dtype)
            self._periodic_index = torch.tensor(self.periodic, dtype=torch.long)
        else:
            self.input_map = None if input_map is None else input_map.to(dtype)
        if activation not in ACTIVATIONS:
            raise ValueError(
                f"network.activation={activation!r} is unknown; choose from {sorted(ACTIVATIONS)}"
            )
        self.activation = activation
        self.act = ACTIVATIONS[activation]
        self._phi = self.act.phi
        self.sizes = [int(in_dim) + len(self.periodic), *[int(h) for h in hidden], int(out_dim)]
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
        self._fast_cache: tuple | None = None  # (theta's key, layers): :meth:`fast_layers`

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

    def forward(self, s: Tensor, theta: Tensor | None = None, fast: bool = False) -> Tensor:
        """``Q(s, .)`` for ``s [K, B, in_dim]`` -> ``[K, B, out_dim]`` (``theta`` default: own;
        ``fast``: see :meth:`forward_layers`).

        The batch is padded to ``aligned(B)`` rows and trimmed (see
        :data:`pirl_cli.learn.layout.ALIGN`)."""
        if fast and theta is None:  # own weights: the cached inference layers
            return self._forward_fast(self.fast_layers(), s)
        return self.forward_layers(self.effective_layers(theta), s, fast)

    def encode(self, s: Tensor) -> Tensor:
        """The first layer's input ``phi(s) [..., d + p]``: ``s`` with ``cos`` in the periodic
        columns and their ``sin`` appended (``s`` itself without periodic inputs).
        Differentiable (autograd sees the chain rule through it)."""
        if not self.periodic:
            return s
        x = torch.index_select(s, -1, self._periodic_index)  # contiguous: aligned blocks
        out = torch.cat((s, torch.sin(x)), dim=-1)
        out[..., self._periodic_index] = torch.cos(x)
        return out

    def forward_layers(self, layers: list[tuple[Tensor, Tensor]], s: Tensor,
                       fast: bool = False) -> Tensor:
        """:meth:`forward` through given layers ``[(W, b), ...]`` (e.g. views of a target
        network cached by the caller, so the hot path does not rebuild them every step);
        ``s`` is the raw input (the periodic encoding is applied here).

        ``fast``: the activation's inference form (:attr:`Activation.fast`, e.g.
        :func:`pirl_cli.learn.activations.tanh_inplace`; not differentiable), for the policies
        a Monte Carlo simulates."""
        if fast:
            return self._forward_fast(self._fast_params(layers), s)
        B = s.shape[1]
        a = self.encode(pad_rows(s))
        last = len(layers) - 1
        phi = self._phi
        for i, (w, b) in enumerate(layers):
            a = torch.baddbmm(b, a, w)
            if i < last:
                a = phi(a)
        return a if a.shape[1] == B else a[:, :B]

    def forward_members(self, s: Tensor, members: Tensor | None = None,
                        fast: bool = False) -> Tensor:
        """:meth:`forward` ``(s, theta[members], fast)``: ``Q(s, .) [J, B, out_dim]`` of the
        members ``members`` of this network's own ``theta`` (a ``LongTensor [J]``; None: all
        K); ``fast`` through their cached inference layers (:meth:`fast_layers`), the same
        numbers without rebuilding the layers per call."""
        if fast:
            return self._forward_fast(self.fast_layers(members), s)
        return self(s, None if members is None else self.theta[members])

    def forward_fast_t(self, s: Tensor, members: Tensor | None = None) -> Tensor:
        """The fast forward's ``Q(s, .)`` of the members ``members`` (a ``LongTensor [J]``;
        None: all K) as it comes out of the output layer, actions first: ``[J, out_dim, B]``
        (``[J, B, out_dim]`` transposed, the same numbers). A greedy policy compares its rows
        elementwise there (:func:`pirl_cli.jobs.critic.argmax_rows`) instead of copying back
        and taking ``argmax(-1)``. The members' inference layers come from :meth:`fast_layers`."""
        return self._forward_fast(self.fast_layers(members), s, transposed=True)

    def fast_layers(self, members: Tensor | None = None) -> list[tuple[Tensor, Tensor]]:
        """The inference layers of this network's own ``theta`` (:meth:`_fast_params` of
        :meth:`effective_layers`), of the members ``members`` (``LongTensor [J]``; None: all),
        computed once while ``theta`` is unchanged: a Monte Carlo calls the fast forward tens
        of thousands of times with the same weights, and rebuilding them (the input map's
        fold, the sigmoid form's ``2 W`` and ``b - 1^T W``, the output layer's transpose) cost
        ~7% of a cart-pole evaluation. Keyed by ``theta``'s storage and version counter
        (every in-place update, an optimiser step or ``copy_``, bumps it), so a changed
        ``theta`` is never read through stale layers (write ``theta`` itself, under no_grad:
        a write through ``theta.data`` has a counter of its own). The selected members' rows
        are the same numbers as those computed from ``theta[members]`` (each member's layers
        depend on its own row only)."""
        key = (self.theta.data_ptr(), self.theta._version)
        cached = self._fast_cache
        if cached is None or cached[0] != key:
            with torch.no_grad():
                cached = (key, self._fast_params(self.effective_layers()))
            self._fast_cache = cached
        if members is None:
            return cached[1]
        return [(w.index_select(0, members), b.index_select(0, members)) for w, b in cached[1]]

    def _fast_params(self, layers: list[tuple[Tensor, Tensor]]) -> list[tuple[Tensor, Tensor]]:
        """The layers ``[(W, b), ...]`` in the form :meth:`_forward_fast` multiplies with:

        - tanh networks run on sigmoids: with ``a = tanh(z) = 2 u - 1``, ``u = sigmoid(2 z)``,
          a layer that reads ``a`` reads ``u`` through ``(2 W, b - 1^T W)`` (``a W = u (2 W) -
          1^T W``), and a layer that feeds a tanh is scaled by 2 (``u = sigmoid(2 z)``);
        - the output layer as its transpose ``(W^T [K, out, in], b^T [K, out, 1])``, for
          ``Q^T = W^T a^T + b^T``."""
        sig = self.act.fast is tanh_inplace
        last = len(layers) - 1
        out = []
        for i, (w, b) in enumerate(layers):
            if sig:
                if i > 0:  # the input is u = (a + 1) / 2
                    w, b = 2.0 * w, b - w.sum(1, keepdim=True)
                if i < last:  # feeds a tanh: u = sigmoid(2 z)
                    w, b = 2.0 * w, 2.0 * b
            if i == last:
                w, b = w.transpose(1, 2).contiguous(), b.transpose(1, 2)
            out.append((w, b))
        return out

    @torch.no_grad()  # inference only (and the scratch buffers are written with out=)
    def _forward_fast(self, fast: list[tuple[Tensor, Tensor]], s: Tensor,
                      transposed: bool = False) -> Tensor:
        """The inference form of :meth:`forward_layers` (no gradient; the same function up to
        rounding, ``tests/test_fast_forward.py``), for the policies a Monte Carlo simulates,
        through the layers ``fast`` of :meth:`_fast_params`:

        - each hidden layer is one product and one in-place sigmoid (tanh networks:
          ``torch.tanh`` took 3-4.5 ns per float32 element on the CPU measured,
          ``torch.sigmoid`` 0.2-0.7); other activations use their :attr:`Activation.fast`
          form or ``phi``;
        - the output layer (as many columns as actions) is taken as its transpose,
          ``Q^T = W^T a^T + b^T``, and copied back (``transposed``: not copied, ``[K, out_dim,
          B]``): MKL's batched product with a narrow output runs at a tenth of its speed
          (32 -> 5 with the argmax: 0.15 ms instead of 0.29 for 8 x 1024 rows).
        """
        B = s.shape[1]
        a = self.encode(pad_rows(s))
        last = len(fast) - 1
        sig = self.act.fast is tanh_inplace
        phi = self.act.fast or self._phi
        for i, (w, b) in enumerate(fast):
            if i == last:
                qt = torch.baddbmm(b, w, a.transpose(1, 2))
                if transposed:
                    return qt if qt.shape[2] == B else qt[:, :, :B]
                a = qt.transpose(1, 2).contiguous()
                break
            # hidden layers alternate between two scratch buffers
            # (:class:`pirl_cli.learn.layout.Scratch`)
            z = layout.SCRATCH.take(i % 2, (a.shape[0], a.shape[1], w.shape[2]), a.dtype)
            a = torch.baddbmm(b, a, w, out=z)
            a = torch.sigmoid(a, out=a) if sig else phi(a)
        return a if a.shape[1] == B else a[:, :B]

    def reference_jet(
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
        S0 = None
        if self.periodic:  # the chain rule through the encoding (module docstring)
            s_extra, (s, v, dirs, S0) = self.encode(s_extra), self.reference_encoding(s, v, dirs)
            d = s.shape[-1]
        rows = torch.cat((s_extra, s, v, dirs.reshape(K, B * w, d)), dim=1)
        if S0 is not None:
            rows = torch.cat((rows, S0), dim=1)
        layers = self.effective_layers()
        last = len(layers) - 1
        for i, (wt, b) in enumerate(layers):
            z = torch.bmm(rows, wt)
            h = z.shape[-1]
            if i == 0 and S0 is not None:
                zp, zv, zt, zs = z.split((P, B, B * w, B), dim=1)
            elif i == 0:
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

    def reference_encoding(self, s: Tensor, v: Tensor, dirs: Tensor
                           ) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """The jet's inputs at the encoded input ``e = phi(s)`` (plain ops, the reference):
        ``(phi(s), J_phi v, J_phi dirs_j, sum_j H_phi[dirs_j, dirs_j])`` for ``s, v [K, B, d]``,
        ``dirs [K, B, w, d]`` (``d cos = -sin t``, ``d sin = cos t``; ``d^2 cos = -cos t^2``,
        ``d^2 sin = -sin t^2`` along a straight line; the other columns: ``J = I``, ``H = 0``)."""
        idx = self._periodic_index
        x = s[..., idx]
        cos, sin = torch.cos(x), torch.sin(x)
        tv, td = v[..., idx], dirs[..., idx]
        jv = torch.cat((v, cos * tv), dim=-1)
        jv[..., idx] = -sin * tv
        jd = torch.cat((dirs, cos.unsqueeze(2) * td), dim=-1)
        jd[..., idx] = -sin.unsqueeze(2) * td
        sq = td.square().sum(dim=2)
        S0 = torch.cat((torch.zeros_like(s), -sin * sq), dim=-1)
        S0[..., idx] = -cos * sq
        return self.encode(s), jv, jd, S0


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
