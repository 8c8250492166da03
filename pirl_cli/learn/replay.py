"""Per-member replay memories, stored as ``[K, capacity, ...]`` tensors (a ring buffer each)."""

from __future__ import annotations

import torch


class EnsembleReplay:
    """K independent ring buffers of transitions ``(s, a, r, s', done)``.

    ``s`` and ``s'`` are stored as network inputs ``[h, x]`` (``h = n dt`` from the integer step
    count); ``a`` as an action index (a finite action set, ``action_dim=None``) or as the control
    value ``[action_dim]`` (continuous actions). Member ``k`` samples uniformly, with
    replacement, from its own filled part only.
    """

    FIELDS = ("s", "a", "r", "s2", "done")

    def __init__(self, K: int, capacity: int, in_dim: int, dtype: torch.dtype,
                 action_dim: int | None = None):
        self.K, self.capacity = K, capacity
        self.s = torch.zeros(K, capacity, in_dim, dtype=dtype)
        self.s2 = torch.zeros(K, capacity, in_dim, dtype=dtype)
        self.a = (torch.zeros(K, capacity, dtype=torch.long) if action_dim is None
                  else torch.zeros(K, capacity, action_dim, dtype=dtype))
        self.r = torch.zeros(K, capacity, dtype=dtype)
        self.done = torch.zeros(K, capacity, dtype=torch.bool)
        self.ptr = torch.zeros(K, dtype=torch.long)
        self.size = torch.zeros(K, dtype=torch.long)
        self._rows = torch.arange(K)

    def add(self, s, a, r, s2, done, mask: torch.Tensor | None = None) -> None:
        """Append one transition per member (``mask [K]``: only for the members where it is
        true; the others, frozen, keep their memory as it is)."""
        if mask is None:
            i = (self._rows, self.ptr)
            self.s[i] = s
            self.a[i] = a
            self.r[i] = r
            self.s2[i] = s2
            self.done[i] = done
            self.ptr = (self.ptr + 1) % self.capacity
            self.size = torch.clamp(self.size + 1, max=self.capacity)
            return
        rows = torch.nonzero(mask).flatten()
        i = (rows, self.ptr[rows])
        self.s[i] = s[rows]
        self.a[i] = a[rows]
        self.r[i] = r[rows]
        self.s2[i] = s2[rows]
        self.done[i] = done[rows]
        step = mask.to(torch.long)
        self.ptr = (self.ptr + step) % self.capacity
        self.size = torch.clamp(self.size + step, max=self.capacity)

    def sample(self, u: torch.Tensor):
        """Minibatch from uniforms ``u [K, B]``: index ``floor(u * size_k)`` per member."""
        idx = (u * self.size.unsqueeze(-1).to(u.dtype)).long()
        idx = torch.minimum(idx, (self.size - 1).clamp(min=0).unsqueeze(-1))
        rows = self._rows.unsqueeze(-1)
        return (self.s[rows, idx], self.a[rows, idx], self.r[rows, idx], self.s2[rows, idx],
                self.done[rows, idx])

    def state(self) -> dict:
        d = {f: getattr(self, f) for f in self.FIELDS}
        d.update(ptr=self.ptr, size=self.size)
        return {k: v.clone() for k, v in d.items()}

    def load(self, st: dict) -> None:
        for k in (*self.FIELDS, "ptr", "size"):
            cur = getattr(self, k)
            val = torch.as_tensor(st[k], dtype=cur.dtype)
            if val.shape != cur.shape:
                raise ValueError(f"replay.{k} has shape {tuple(val.shape)}, expected "
                                 f"{tuple(cur.shape)}")
            setattr(self, k, val.clone())
