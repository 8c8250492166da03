"""The project's batched layer products at shifted output offsets (torch only, no pirl import:
a subprocess can run it under MKL's default mode; see tests/test_alignment.py)."""

from __future__ import annotations

import torch

# (rows, inner width, output width): the workspace's greedy and jet passes, the TD target and an
# evaluation batch with odd row counts (as before the padding), for the output widths of the
# shipped networks (5 or 25 actions, a TD3 critic's 2, hidden 32 / 64) and the window of widths
# where the rounding was seen to depend on alignment (5-11 on an AMD EPYC)
SHAPES = [(rows, inner, out) for rows, inner in ((65, 32), (129, 64), (110, 32))
          for out in (1, 2, 5, 7, 9, 11, 25, 32)]


def differing_offsets(rows: int, inner: int, out: int, offsets=range(16),
                      dtype=torch.float32) -> list[int]:
    """The element offsets of an output buffer at which ``baddbmm`` (a layer) or ``bmm`` (a
    tangent pass) gives other bits than at the first offset."""
    g = torch.Generator().manual_seed(rows * 1000 + inner * 10 + out)
    a = torch.randn(1, rows, inner, generator=g, dtype=dtype)
    W = torch.randn(1, inner, out, generator=g, dtype=dtype)
    b = torch.randn(1, 1, out, generator=g, dtype=dtype)
    ref = None
    bad = []
    for off in offsets:
        buf = torch.zeros(off + rows * out, dtype=dtype)
        o = buf[off:].view(1, rows, out)
        torch.baddbmm(b, a, W, out=o)
        res_add = o.clone()
        torch.bmm(a, W, out=o)
        res = (res_add, o.clone())
        if ref is None:
            ref = res
        elif not (torch.equal(res[0], ref[0]) and torch.equal(res[1], ref[1])):
            bad.append(off)
    return bad


if __name__ == "__main__":
    import json
    import sys

    offsets = json.loads(sys.argv[1]) if len(sys.argv) > 1 else list(range(16))
    print(json.dumps({str(s): differing_offsets(*s, offsets=offsets) for s in SHAPES}))
