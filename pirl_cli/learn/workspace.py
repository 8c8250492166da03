"""The fused derivative workspace: preallocated buffers and a hand-written forward and reverse
pass of the PINN update for all K members at once (the training hot path).

It computes what :meth:`pirl_cli.learn.model.EnsembleMLP.reference_jet` (the plain reference,
autograd on
torch ops) computes, and ``tests/test_derivatives.py`` pins the two together; the recurrences
are in :mod:`pirl_cli.learn.model`'s docstring.
"""

from __future__ import annotations

from types import SimpleNamespace

import torch

from pirl_cli.learn.layout import aligned
from pirl_cli.learn.model import EnsembleMLP, Tensor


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

    Periodic inputs (``model.periodic``, issue 20 item 2; the encoding ``e = phi(s)`` of
    :mod:`pirl_cli.learn.model`'s docstring): ``acts[0] [K, R, d]`` holds the raw rows (the input
    views above write there) and ``layer_in[0] [K, R, d + p]`` the first layer's input (without
    periodic inputs they are one buffer): ``phi(s)`` on the primal rows, ``J_phi t_j`` on the
    ``t_j`` rows and ``J_phi v + 1/2 sum_j H_phi[t_j, t_j]`` on the ``c`` rows (at the input,
    ``c = v + S/2`` with ``S = sum_j H_phi[t_j, t_j]``: the directions themselves are constant);
    zero rows stay zero. :meth:`greedy` writes its rows (``_encode_greedy``), :meth:`jet` the
    others (``_encode_rest``); nothing flows back through ``phi`` (the gradient is w.r.t. theta).
    For the ``j``-th periodic input ``c`` (sin in column ``d + j``), fields of ``_per[j]``::

        x_greedy, x_data      contiguous copies of s_c on the greedy / data rows, each
                              member's block aligned (cos and sin are vectorised kernels)
        cos_greedy, ...       cos s_c, sin s_c of those; cos_P, sin_P: at S_P
        t_raw                 t_{j,c} (j < w) and v_c: column c of the raw tangent rows
        t_cos, t_sin          J_phi: -sin s_c t_c and cos s_c t_c (columns c and d + j)
        t_sq                  1/2 sum_j t_{j,c}^2; the c rows' columns c and d + j then get
                              -cos s_c t_sq and -sin s_c t_sq (1/2 H_phi)

    The plain implementation of the same mathematics is :meth:`EnsembleMLP.reference_jet` (autograd
    on torch ops); ``tests/test_derivatives.py`` pins this one to it and to ``torch.func``.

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
        K, d = model.K, model.in_dim  # d: the raw input width (model.sizes[0]: encoded)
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

        self.acts = [z(K, R, d), *[z(K, R, h) for h in widths[1:-1]]]
        # the first layer's input: acts[0] itself, or its periodic encoding (_encode_*)
        self.periodic = model.periodic
        self.layer_in = [z(K, R, widths[0]) if self.periodic else self.acts[0], *self.acts[1:]]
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
            lin = self.layer_in[i]
            lv = SimpleNamespace(
                width=h, in_greedy=lin[:, :G], in_rest=lin[:, G:], in_all=lin,
                z_greedy=zg, z_rest=Z, z_data=Z[:, :self.n_D], residual_out=Z[:, C0 - G:C1 - G],
                in_transposed=lin.transpose(1, 2), g_z=gz, g_z_primal=gz[:, :D1],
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
            h1, de = widths[1], widths[0]  # de: the encoded input width
            self._W0 = z(K, de, h1)
            self._b0 = z(K, 1, h1)
            self._scale_col = imap.scale.view(1, de, 1)
            self._neg_shift_row = (-imap.shift).view(1, 1, de).expand(K, 1, de)
            self._neg_shift_col = (-imap.shift).view(1, de, 1)
        self._q_greedy = self.zg[-1][:, :E + 1]
        self.a_greedy = torch.zeros(K, E + 1, dtype=torch.long)
        self.a_B, self.a_P, self.a_env = (self.a_greedy[:, :p0], self.a_greedy[:, p0:p1],
                                          self.a_greedy[:, E])
        self._unsq = {id(t): (t, t.unsqueeze(-1)) for t in (self.a_B, self.a_P)}
        if self.periodic:
            self._periodic_buffers()

    def _periodic_buffers(self) -> None:
        """Buffers and views of the periodic encoding (the model's docstring): for periodic
        input ``c`` (its ``j``-th), the raw column ``acts[0][..., c]`` becomes ``cos`` in column
        ``c`` of ``layer_in[0]`` and ``sin`` in column ``d + j``. ``cos`` and ``sin`` are taken
        of contiguous copies ``[K, aligned rows]`` (each member's block aligned: a vectorised
        kernel treats every member's elements alike); the rest is exact arithmetic."""
        K, d, G, E, nc, w = self.K, self.d, self.G, self.E, self.nc, self.w
        D0, D1, T0, C0, C1 = self.D0, self.D1, self.T0, self.C0, self.C1
        raw, enc = self.acts[0], self.layer_in[0]
        z = lambda *s: torch.zeros(*s, dtype=raw.dtype)  # noqa: E731
        E1 = E + 1
        self._enc_copy = [(raw[:, :E1], enc[:, :E1, :d])]  # greedy rows
        self._enc_copy_rest = [(raw[:, D0:D1], enc[:, D0:D1, :d])]
        if nc:
            self._enc_copy_rest.append((raw[:, T0:C1], enc[:, T0:C1, :d]))
        self._per = []
        nDa = aligned(self.n_D)
        for j, c in enumerate(self.periodic):
            pv = SimpleNamespace(
                greedy=_cos_sin_part(z, K, G, E1, raw[:, :G, c], enc[:, :E1, c],
                                     enc[:, :E1, d + j]),
                data=_cos_sin_part(z, K, nDa, self.n_D, raw[:, D0:D1, c], enc[:, D0:D1, c],
                                   enc[:, D0:D1, d + j], source_rows=self.n_D))
            pv.x_greedy, pv.cos_greedy, pv.sin_greedy = (pv.greedy.x, pv.greedy.cos,
                                                         pv.greedy.sin)
            pv.x_data, pv.cos_data, pv.sin_data = pv.data.x, pv.data.cos, pv.data.sin
            if nc:
                # the collocation points' cos and sin, broadcast over the w + 1 tangent rows
                pv.cos_P = pv.cos_greedy[:, self.p0:self.p1]
                pv.sin_P = pv.sin_greedy[:, self.p0:self.p1]
                pv.cos_P_rows, pv.sin_P_rows = pv.cos_P.unsqueeze(1), pv.sin_P.unsqueeze(1)
                # t_{j,c} (j < w) and v_c: raw tangent rows, column c, [K, w + 1, n_P]
                pv.t_raw = raw[:, T0:C1, c].view(K, w + 1, nc)
                pv.t_cos = enc[:, T0:C1, c].view(K, w + 1, nc)  # J: -sin t_c
                pv.t_sin = enc[:, T0:C1, d + j].view(K, w + 1, nc)  # J: cos t_c
                pv.c_cos, pv.c_sin = enc[:, C0:C1, c], enc[:, C0:C1, d + j]
                pv.tmp_rows = z(K, w + 1, nc)
                pv.t_sq, pv.t_sq_j, pv.tmp = z(K, nc), z(K, nc), z(K, nc)
            self._per.append(pv)

    def _encode_greedy(self) -> None:
        """``layer_in[0]``'s greedy rows from the raw ones: ``phi(s)``."""
        for src, dst in self._enc_copy:
            dst.copy_(src)
        for pv in self._per:
            _write_cos_sin(pv.greedy)

    def _encode_rest(self) -> None:
        """``layer_in[0]``'s other rows (after :meth:`_encode_greedy`, whose cos and sin of
        ``S_P`` they use): ``phi(S_D)``; ``J_phi t_j``; the combined row
        ``J_phi v + 1/2 sum_j H_phi[t_j, t_j]`` (the directions' own second-order term is 0)."""
        for src, dst in self._enc_copy_rest:
            dst.copy_(src)
        w = self.w
        for pv in self._per:
            _write_cos_sin(pv.data)
            if not self.nc:
                continue
            # J_phi: d cos = -sin t_c, d sin = cos t_c (plain products: exact, so position-
            # independent)
            torch.mul(pv.t_raw, pv.sin_P_rows, out=pv.tmp_rows)
            torch.neg(pv.tmp_rows, out=pv.t_cos)
            torch.mul(pv.t_raw, pv.cos_P_rows, out=pv.t_sin)
            # 1/2 H_phi: -cos/2 sum_j t_{j,c}^2, -sin/2 sum_j t_{j,c}^2 (into the c row)
            torch.mul(pv.t_raw[:, 0], pv.t_raw[:, 0], out=pv.t_sq)
            for j in range(1, w):
                torch.mul(pv.t_raw[:, j], pv.t_raw[:, j], out=pv.t_sq_j)
                pv.t_sq.add_(pv.t_sq_j)
            pv.t_sq.mul_(0.5)
            torch.mul(pv.cos_P, pv.t_sq, out=pv.tmp)
            pv.c_cos.sub_(pv.tmp)
            torch.mul(pv.sin_P, pv.t_sq, out=pv.tmp)
            pv.c_sin.sub_(pv.tmp)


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
        if self.periodic:
            self._encode_greedy()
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
        if self.periodic:
            self._encode_rest()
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
                torch.bmm(lv.g_z.transpose(1, 2), lv.in_all, out=self._gW_last_t)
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


def _cos_sin_part(z, K: int, rows: int, used: int, raw_col: Tensor, enc_cos: Tensor,
                  enc_sin: Tensor, source_rows: int | None = None) -> SimpleNamespace:
    """Buffers of one pass's periodic column: ``x [K, rows]`` (``rows`` aligned) takes the raw
    column (``source_rows`` of it: all ``rows`` if None), ``cos``/``sin`` of it, of which the
    first ``used`` rows go to the encoded input's columns ``enc_cos``/``enc_sin``."""
    x = z(K, rows)
    part = SimpleNamespace(x=x, cos=z(K, rows), sin=z(K, rows), raw=raw_col, enc_cos=enc_cos,
                           enc_sin=enc_sin)
    part.x_src = x if source_rows is None else x[:, :source_rows]
    part.cos_used, part.sin_used = part.cos[:, :used], part.sin[:, :used]
    return part


def _write_cos_sin(part: SimpleNamespace) -> None:
    """``cos`` and ``sin`` of a raw column into the encoded input (:func:`_cos_sin_part`)."""
    part.x_src.copy_(part.raw)
    torch.cos(part.x, out=part.cos)
    torch.sin(part.x, out=part.sin)
    part.enc_cos.copy_(part.cos_used)
    part.enc_sin.copy_(part.sin_used)
