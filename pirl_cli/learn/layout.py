"""Where the network's numbers live in memory, so that member ``k`` of a batched ensemble computes
the bits of its standalone run by construction (pirl_cli/blas.py): the spare output of a
one-output network (:func:`padded_outputs`), blocks aligned to :data:`ALIGN` elements
(:func:`aligned`, :func:`pad_rows`), and the fast forward's reused scratch buffers
(:class:`Scratch`)."""

from __future__ import annotations

import math
import threading
from collections.abc import Sequence

import torch

Tensor = torch.Tensor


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


class Scratch(threading.local):
    """Per-thread flat buffers that the fast forward's hidden layers write into
    (:meth:`EnsembleMLP._forward_fast`), reused from call to call.

    Why: a Monte Carlo of an ensemble policy runs the fast forward on blocks of ~2048 rows
    tens of thousands of times; a fresh ``[K, rows, width]`` output per layer is a fresh
    allocation of a few MiB, and glibc returns such blocks to the kernel and maps them again, so
    every layer paid its page faults on first touch (profiled: ``aten::copy_``, the bias
    broadcast into the fresh output, 25% of a TD3 ensemble's Monte Carlo). A buffer here grows to
    the largest size asked for and is viewed at the size needed (a contiguous prefix, so a view
    starts where the buffer does: 64-byte aligned). The values computed are the same kernels'
    on the same inputs (MKL's strict mode makes them independent of the output's address,
    pirl_cli/blas.py): nothing changes but the time. Thread-local, so the Monte Carlo's worker
    threads never share one; the forward returns a fresh tensor, never a view of these.
    """

    def __init__(self) -> None:
        self.buffers: dict[tuple[int, torch.dtype], Tensor] = {}

    def take(self, slot: int, shape: Sequence[int], dtype: torch.dtype) -> Tensor:
        """A contiguous ``shape`` view of buffer ``slot`` (contents undefined)."""
        n = math.prod(int(d) for d in shape)
        buf = self.buffers.get((slot, dtype))
        if buf is None or buf.numel() < n:
            buf = torch.empty(n, dtype=dtype)
            self.buffers[(slot, dtype)] = buf
        return buf[:n].view(*shape)


SCRATCH = Scratch()
