"""Per-member random streams.

Every member of an ensemble owns a ``torch.Generator`` seeded with its own seed. All the
randomness one training step needs (episode reset, exploration, the noise increment, the replay
indices and the collocation points) is one fixed-length row of uniforms ``U[0,1)`` taken from
that member's stream. Rows are drawn in chunks to keep the per-step cost low; because the row
layout and the chunk size are fixed, member ``k`` of an ensemble sees exactly the numbers a
standalone run with seed ``seed + k`` sees. The state (generator, current chunk, position) is
saved in checkpoints for exact resume.
"""

from __future__ import annotations

import math

import torch


def normals(u1: torch.Tensor, u2: torch.Tensor) -> torch.Tensor:
    """Standard normals from two uniforms by Box--Muller (``1 - u1`` in (0, 1] avoids log 0)."""
    return torch.sqrt(-2.0 * torch.log1p(-u1)) * torch.cos((2.0 * math.pi) * u2)


class MemberStreams:
    def __init__(self, generators: list[torch.Generator], row: int, chunk: int = 256,
                 dtype: torch.dtype = torch.float32):
        self.generators = generators
        self.row, self.chunk, self.dtype = int(row), int(chunk), dtype
        self.buf = torch.empty(len(generators), 0, self.row, dtype=dtype)
        self.pos = 0

    def _refill(self) -> None:
        self.buf = torch.stack([
            torch.rand(self.chunk * self.row, generator=g, dtype=self.dtype).view(
                self.chunk, self.row)
            for g in self.generators
        ])
        self.pos = 0

    def next(self) -> torch.Tensor:
        """The next row of every member: ``[K, row]``."""
        if self.pos >= self.buf.shape[1]:
            self._refill()
        out = self.buf[:, self.pos]
        self.pos += 1
        return out

    def state(self) -> dict:
        return {
            "generator": torch.stack([g.get_state() for g in self.generators]),
            "buf": self.buf.clone(),
            "pos": torch.tensor(self.pos),
        }

    def load(self, st: dict) -> None:
        gs = torch.as_tensor(st["generator"], dtype=torch.uint8)
        for g, s in zip(self.generators, gs, strict=True):
            g.set_state(s.clone())
        self.buf = torch.as_tensor(st["buf"], dtype=self.dtype).clone()
        self.pos = int(st["pos"])
