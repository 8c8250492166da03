"""Adam over a flat ``[K, P]`` parameter tensor with a per-member mask and step count.

``torch.optim.Adam`` would move every member on every call (and its momentum moves parameters
even for a zero gradient), so a member that has finished its episodes, or has not yet filled
its replay memory, would drift. Here each member has its own step count and is updated only
while its mask is set, so member ``k`` follows exactly the trajectory of a standalone run.
The update is Kingma & Ba's Adam, as ``torch.optim.Adam`` computes it.
"""

from __future__ import annotations

import torch


class MaskedAdam:
    def __init__(
        self, theta: torch.Tensor, lr: float, betas: tuple[float, float] = (0.9, 0.999),
        eps: float = 1e-8,
    ):
        self.theta = theta
        self.lr = float(lr)
        self.b1, self.b2 = float(betas[0]), float(betas[1])
        self.eps = float(eps)
        K = theta.shape[0]
        self.m = torch.zeros_like(theta)
        self.v = torch.zeros_like(theta)
        self.t = torch.zeros(K, dtype=torch.float64)

    @torch.no_grad()
    def step(self, grad: torch.Tensor, mask: torch.Tensor) -> None:
        """Update members where ``mask [K]`` is true with gradient ``grad [K, P]``."""
        mk = mask.unsqueeze(-1)
        self.t += mask.to(torch.float64)
        m_new = torch.lerp(self.m, grad, 1.0 - self.b1)
        v_new = torch.lerp(self.v, grad * grad, 1.0 - self.b2)
        self.m = torch.where(mk, m_new, self.m)
        self.v = torch.where(mk, v_new, self.v)
        t = self.t.clamp(min=1.0)
        bc1 = (1.0 - self.b1**t).to(self.theta.dtype).unsqueeze(-1)
        bc2 = (1.0 - self.b2**t).to(self.theta.dtype).unsqueeze(-1)
        step = (self.lr / bc1) * self.m / ((self.v / bc2).sqrt() + self.eps)
        self.theta.sub_(torch.where(mk, step, torch.zeros_like(step)))

    def state_dict(self) -> dict[str, torch.Tensor]:
        return {"m": self.m.clone(), "v": self.v.clone(), "t": self.t.clone()}

    def load_state_dict(self, st: dict[str, torch.Tensor]) -> None:
        self.m = st["m"].to(self.theta).clone()
        self.v = st["v"].to(self.theta).clone()
        self.t = st["t"].to(torch.float64).clone()
