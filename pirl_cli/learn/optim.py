"""Adam over a flat ``[K, P]`` parameter tensor with a per-member mask and step count.

``torch.optim.Adam`` would move every member on every call (and its momentum moves parameters
even for a zero gradient), so a member that has finished its episodes, or has not yet filled
its replay memory, would drift. Here each member has its own step count and is updated only
while its mask is set, so member ``k`` follows exactly the trajectory of a standalone run.

The update is Kingma & Ba's Adam computed by torch's fused CPU kernel (``torch._fused_adam_``,
what ``torch.optim.Adam(fused=True)`` runs), each member row passed as its own parameter with
its own step count: one call per step for all members, and member ``k``'s arithmetic does not
depend on the others. Without that kernel the same formula runs as tensor ops.
"""

from __future__ import annotations

import torch

_FUSED = hasattr(torch, "_fused_adam_")


class MaskedAdam:
    def __init__(
        self, theta: torch.Tensor, lr: float | torch.Tensor,
        betas: tuple[float, float] = (0.9, 0.999), eps: float = 1e-8,
    ):
        self.theta = theta
        self.lr = lr if isinstance(lr, torch.Tensor) else float(lr)
        self.b1, self.b2 = float(betas[0]), float(betas[1])
        self.eps = float(eps)
        K = theta.shape[0]
        self.m = torch.zeros_like(theta)
        self.v = torch.zeros_like(theta)
        self.t = torch.zeros(K, dtype=torch.float64)
        self._rows_key: tuple | None = None
        self._grad_key: torch.Tensor | None = None

    def _rows(self, grad: torch.Tensor):
        key = (self.theta, self.m, self.v, self.t)
        if self._rows_key is None or any(a is not b for a, b in zip(key, self._rows_key,
                                                                       strict=True)):
            self._rows_key = key
            self._lists = [list(x.detach().unbind(0)) for x in key]
        if grad is not self._grad_key:
            self._grad_key, self._grad_rows = grad, list(grad.unbind(0))
        return (*self._lists, self._grad_rows)

    def step(self, grad: torch.Tensor, mask: torch.Tensor, everyone: bool | None = None
             ) -> None:
        """Update members where ``mask [K]`` is true with gradient ``grad [K, P]``
        (``everyone``: the caller already knows whether ``mask`` is all true)."""
        if not _FUSED:
            return self._step_ops(grad, mask)
        th, m, v, t, g = self._rows(grad)
        if everyone is None:
            everyone = bool(mask.all())
        idx = list(range(len(th))) if everyone else torch.nonzero(mask).flatten().tolist()
        if not idx:
            return
        if isinstance(self.lr, torch.Tensor):
            # a per-member schedule: one fused call per distinct learning rate
            groups: dict[float, list[int]] = {}
            lrs = self.lr.tolist()
            for k in idx:
                groups.setdefault(lrs[k], []).append(k)
        else:
            groups = {self.lr: idx}
        for lr, ks in groups.items():
            sel = [[x[k] for k in ks] for x in (th, m, v, t, g)] if len(ks) != len(th) \
                else [th, m, v, t, g]
            torch._foreach_add_(sel[3], 1.0)
            torch._fused_adam_(sel[0], sel[4], sel[1], sel[2], [], sel[3], lr=lr,
                               beta1=self.b1, beta2=self.b2, weight_decay=0.0, eps=self.eps,
                               amsgrad=False, maximize=False)

    @torch.no_grad()
    def _step_ops(self, grad: torch.Tensor, mask: torch.Tensor) -> None:

        mk = mask.unsqueeze(-1)
        self.t += mask.to(torch.float64)
        t = self.t.clamp(min=1.0)
        dt = self.theta.dtype
        # ``lr`` is a float, or a per-member ``[K]`` tensor (a learning-rate schedule)
        step_size = (self.lr / (1.0 - self.b1**t)).to(dt).unsqueeze(-1)
        bc2_sqrt = (1.0 - self.b2**t).sqrt().to(dt).unsqueeze(-1)
        m = torch.lerp(self.m, grad, 1.0 - self.b1)
        v = (self.v * self.b2).addcmul_(grad, grad, value=1.0 - self.b2)
        upd = torch.div(m, v.sqrt().div_(bc2_sqrt).add_(self.eps)).mul_(step_size)
        self.m.copy_(torch.where(mk, m, self.m))
        self.v.copy_(torch.where(mk, v, self.v))
        self.theta.sub_(torch.where(mk, upd, torch.zeros_like(upd)))

    def state_dict(self) -> dict[str, torch.Tensor]:
        return {"m": self.m.clone(), "v": self.v.clone(), "t": self.t.clone()}

    def load_state_dict(self, st: dict[str, torch.Tensor]) -> None:
        """Adam's moments and step counts; ValueError on a shape that does not fit."""
        for key, shape in (("m", self.theta.shape), ("v", self.theta.shape),
                           ("t", self.t.shape)):
            if tuple(st[key].shape) != tuple(shape):
                raise ValueError(f"optim.{key} has shape {tuple(st[key].shape)}, expected "
                                 f"{tuple(shape)}")
        self.m = st["m"].to(self.theta).clone()
        self.v = st["v"].to(self.theta).clone()
        self.t = st["t"].to(torch.float64).clone()
