"""Per-member random streams.

Every member of an ensemble owns a ``torch.Generator`` seeded with its own seed. All the
randomness one training step needs (episode reset, exploration, the noise increment, the replay
indices and the collocation points) is one fixed-length row of uniforms ``U[0,1)`` taken from
that member's stream. Rows are drawn in chunks to keep the per-step cost low. Each member has
its own position in its own chunk and draws a row only when it takes a step, so a member that
has finished its episodes (and waits for the others) draws nothing: because the row layout and
the chunk size are fixed, member ``k`` of an ensemble sees exactly the rows a standalone run
with seed ``seed + k`` sees, in the same order. The state (generators, current chunks,
positions) is saved in checkpoints for exact resume.
"""

from __future__ import annotations

import math

import torch


def normals(u1: torch.Tensor, u2: torch.Tensor) -> torch.Tensor:
    """Standard normals from two uniforms by Box--Muller (``1 - u1`` in (0, 1] avoids log 0)."""
    return torch.sqrt(-2.0 * torch.log1p(-u1)) * torch.cos((2.0 * math.pi) * u2)


class MemberStreams:
    """K streams of rows of uniforms, ``buf [K, chunk, row]``, one position per member.

    :meth:`advance` moves the members that step to their next row (refilling the chunk of a
    member whose chunk is used up); :attr:`pos` ``[K]`` (Python ints) is one past each member's
    current row, so member ``k``'s current row is ``buf[k, pos[k] - 1]``. :meth:`take_fresh`
    names the members whose chunk changed since it was last called (a refill or a load), so that
    a caller can redo what it precomputes per chunk.
    """

    def __init__(self, generators: list[torch.Generator], row: int, chunk: int = 256,
                 dtype: torch.dtype = torch.float32):
        self.generators = generators
        self.row, self.chunk, self.dtype = int(row), int(chunk), dtype
        self.K = len(generators)
        self.buf = torch.zeros(self.K, self.chunk, self.row, dtype=dtype)
        self.pos = [self.chunk] * self.K  # used up: the first step refills
        self._fresh: list[int] = []

    def _refill(self, k: int) -> None:
        self.buf[k] = torch.rand(self.chunk * self.row, generator=self.generators[k],
                                 dtype=self.dtype).view(self.chunk, self.row)
        self.pos[k] = 0
        self._fresh.append(k)

    def advance(self, active: list[bool] | None = None) -> None:
        """Move every member (``active=None``) or the members with ``active[k]`` one row on."""
        for k in range(self.K):
            if active is not None and not active[k]:
                continue
            if self.pos[k] >= self.chunk:
                self._refill(k)
            self.pos[k] += 1

    def next(self) -> torch.Tensor:
        """Advance every member; their current rows ``[K, row]``.

        The whole-ensemble form of :meth:`advance` plus a read, for the tests
        (tests/test_problem.py); the trainers advance and read through their step inputs."""
        self.advance()
        return torch.stack([self.buf[k, p - 1] for k, p in enumerate(self.pos)])

    def take_fresh(self) -> list[int]:
        """The members whose chunk changed since the last call (sorted, each once)."""
        fresh, self._fresh = sorted(set(self._fresh)), []
        return fresh

    def state(self) -> dict:
        return {
            "generator": torch.stack([g.get_state() for g in self.generators]),
            "buf": self.buf.clone(),
            "pos": torch.tensor(self.pos, dtype=torch.long),
        }

    def load(self, st: dict) -> None:
        gs = torch.as_tensor(st["generator"], dtype=torch.uint8)
        for g, s in zip(self.generators, gs, strict=True):
            g.set_state(s.clone())
        buf = torch.as_tensor(st["buf"], dtype=self.dtype)
        if tuple(buf.shape) != (self.K, self.chunk, self.row):
            raise ValueError(f"rng.buf has shape {tuple(buf.shape)}, expected "
                             f"{(self.K, self.chunk, self.row)}")
        self.buf = buf.clone()
        pos = torch.as_tensor(st["pos"]).reshape(-1).tolist()
        if len(pos) != self.K:
            raise ValueError(f"rng.pos has {len(pos)} entries, expected {self.K}")
        self.pos = [int(p) for p in pos]
        self._fresh = list(range(self.K))


def derived_generator(*keys: int | str) -> torch.Generator:
    """A ``torch.Generator`` seeded from a tuple of keys (ints and strings), e.g.
    ``("mc", eval_seed, "member", seed, "eval10")``: independent streams that are the same
    whichever command asks for them and do not depend on how many were drawn before. The seed
    is the first 8 bytes of the SHA-256 of the keys' ``repr`` (unambiguous for any tuple)."""
    import hashlib

    norm = tuple(k if isinstance(k, str) else int(k) for k in keys)  # np.int64 -> int
    digest = hashlib.sha256(repr(norm).encode()).digest()
    return torch.Generator().manual_seed(int.from_bytes(digest[:8], "little"))


class ChunkTables:
    """What a trainer precomputes from each member's chunk of uniforms: ``[K, chunk, ...]``
    tables, one per named input (start states, exploration draws, noise increments,
    collocation and boundary points...), built member by member by ``build(chunk [C, row]) ->
    {name: [C, ...]}`` with exactly the per-row formulas (so a member's numbers do not depend on
    K), and rebuilt for the members whose chunk is new (:meth:`MemberStreams.take_fresh`).

    Members step through their chunks in lock step until one is frozen or a resume loads them
    at different positions; :meth:`row` and :meth:`at` then gather each member's own row.
    """

    def __init__(self, K: int, build):
        self.K, self.build = K, build
        self.rows = torch.arange(K)
        self.tables: dict[str, torch.Tensor] = {}

    def prepare(self, streams: MemberStreams, members) -> None:
        """Rebuild the tables of ``members``; each table is also an attribute."""
        for k in members:
            for key, v in self.build(streams.buf[k]).items():
                if key not in self.tables:
                    self.tables[key] = torch.zeros((self.K, *v.shape), dtype=v.dtype)
                    setattr(self, key, self.tables[key])
                self.tables[key][k] = v

    def refresh(self, streams: MemberStreams, everyone: bool = False) -> None:
        """Rebuild the members whose chunk changed (all of them with ``everyone``)."""
        fresh = streams.take_fresh()
        if everyone or fresh:
            self.prepare(streams, range(self.K) if everyone else fresh)

    @staticmethod
    def row(pos: list[int]) -> int | torch.Tensor:
        """The current row of every member: one int when they agree, else ``[K]``."""
        p0 = pos[0]
        if all(p == p0 for p in pos):
            return p0 - 1
        return torch.tensor(pos, dtype=torch.long) - 1

    def at(self, table: torch.Tensor, j: int | torch.Tensor) -> torch.Tensor:
        """``table[k, j_k]`` for every member ``k`` of a ``[K, chunk, ...]`` table."""
        if isinstance(j, int):
            return table[:, j]
        return table[self.rows, j]
