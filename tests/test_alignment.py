"""Member k of an ensemble equals its standalone run by construction (issue 19).

Two halves, each tested on its own:

- MKL's strict CNR mode (pirl_cli/blas.py): the project's batched products give the same bits
  wherever their output starts (each of 16 float offsets of a buffer);
- the aligned layout (pirl_cli/learn/layout.py, ``ALIGN``): every member's block of every batched
buffer
  starts on a multiple of 16 elements, so even without strict mode (``MKL_CBWR=AUTO``, in a
  subprocess that leaves MKL in its default mode) member k's products see what a standalone
  run's (offset 0) see.

On a CPU whose MKL rounds by alignment (seen on an AMD EPYC, AVX2: output widths 5-11 at every
offset that is not a multiple of 4 floats), ``env -u MKL_CBWR python tests/_products.py`` lists
the offsets that differ: the failure the two halves remove.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest
import torch

from pirl_cli import blas
from pirl_cli.learn.layout import ALIGN, aligned
from pirl_cli.learn.model import EnsembleMLP
from pirl_cli.learn.workspace import JetWorkspace

sys.path.insert(0, os.path.dirname(__file__))

from _products import SHAPES, differing_offsets  # noqa: E402


def test_strict_mode_is_on():
    if blas.mode() == "no MKL":
        pytest.skip("this torch has no MKL")
    assert blas.mode() == "strict"
    assert os.environ.get("MKL_CBWR") == blas.STRICT_ENV


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_batched_products_identical_at_every_output_offset(dtype):
    """Strict mode: 16 float offsets of the output, the same bits, for every product shape."""
    bad = {s: differing_offsets(*s, dtype=dtype) for s in SHAPES}
    assert not {s: b for s, b in bad.items() if b}


def test_aligned_offsets_identical_without_strict_mode():
    """The layout alone: under MKL's default mode (no CNR: ``MKL_CBWR`` unset, in a process
    that never imports pirl), outputs that start on multiples of ALIGN elements (where the
    padded layout puts every member's block) give the same bits."""
    env = {k: v for k, v in os.environ.items() if k != "MKL_CBWR"}
    offsets = [0, ALIGN, 2 * ALIGN, 3 * ALIGN, 7 * ALIGN]
    out = subprocess.run([sys.executable, os.path.join(os.path.dirname(__file__), "_products.py"),
                          json.dumps(offsets)], env=env, capture_output=True, text=True,
                         check=True)
    res = json.loads(out.stdout.strip().splitlines()[-1])
    assert len(res) == len(SHAPES)
    assert not {s: b for s, b in res.items() if b}


def _block_starts(t: torch.Tensor) -> list[int]:
    """The element offset (from the storage's start) of each member's block of ``t [K, ...]``."""
    return [t.storage_offset() + k * t.stride(0) for k in range(t.shape[0])]


@pytest.mark.parametrize("sizes", [(64, 64, 64, 2), (7, 9, 13, 1), (33, 0, 50, 3)])
def test_every_members_block_is_aligned(sizes):
    """Every batched buffer of the workspace and every part of the flat parameters: each
    member's block starts on a multiple of ALIGN elements, the storage itself on 64 bytes."""
    n_B, n_P, n_D, w = sizes
    gens = [torch.Generator().manual_seed(k) for k in range(3)]
    net = EnsembleMLP(3, [32, 17], 5, "tanh", gens)
    assert net.num_params % ALIGN == 0
    assert all(off % ALIGN == 0 for off, _, _ in net._shapes)
    assert all(o % ALIGN == 0 for o in net._bias_offsets)
    ws = JetWorkspace(net, n_B, n_P, n_D, w, with_pde=n_P > 0)
    assert ws.G % ALIGN == 0 and (ws.R - ws.G) % ALIGN == 0 and ws.G == aligned(ws.E + 1)
    tensors = [*ws.acts, *ws.zg, *ws.zj, *[g for g in ws.gin if g is not None], *ws.gz,
               ws.grad, *[lv.in_greedy for lv in ws.layer_views],
               *[lv.in_rest for lv in ws.layer_views]]
    for t in tensors:
        assert t.untyped_storage().data_ptr() % 64 == 0
        assert all(s % ALIGN == 0 for s in _block_starts(t)), tuple(t.shape)
    for W, b in net.layers():
        assert all(s % ALIGN == 0 for s in _block_starts(W) + _block_starts(b))


def test_padding_changes_no_value():
    """The padded layout is the old one with zeros between the parts: the same initial weights
    (drawn in the same order), the back-to-back layout maps into it, and a padded forward is the
    plain product on the real rows."""
    gens = [torch.Generator().manual_seed(3)]
    net = EnsembleMLP(3, [32, 32], 5, "tanh", gens)
    g = torch.Generator().manual_seed(3)
    dense = []
    for _, fi, fo in net._shapes:
        bound = 1.0 / fi ** 0.5
        dense += [(torch.rand(fi * fo, generator=g) * 2 - 1) * bound,
                  (torch.rand(fo, generator=g) * 2 - 1) * bound]
    dense = torch.cat(dense).unsqueeze(0)
    assert dense.shape[1] == net.dense_params < net.num_params
    assert torch.equal(net.from_dense(dense), net.theta.detach())
    s = torch.randn(1, 37, 3, dtype=torch.float64)
    net64 = EnsembleMLP(3, [32, 32], 5, "tanh", [torch.Generator().manual_seed(3)],
                        dtype=torch.float64)
    ref, layers = s, net64.layers()
    for i, (W, b) in enumerate(layers):
        ref = ref @ W + b
        if i < len(layers) - 1:
            ref = torch.tanh(ref)
    torch.testing.assert_close(net64(s), ref, rtol=1e-12, atol=1e-12)
    assert net64(s).shape == (1, 37, 5)
    with pytest.raises(ValueError, match="columns"):
        net.from_dense(torch.zeros(1, net.dense_params + 1))


def test_thread_count_changes_no_bit(tmp_path):
    """The same run with threads=1 and threads=2 (MKL strict mode: products do not depend on
    the thread count; the elementwise ops are per element): identical metrics and weights."""
    import h5py
    import numpy as np
    from conftest import make_cfg

    from pirl_cli.jobs.train import train

    base = ("progress=false", "num_seeds=2", "seed=3", "episodes=12", "tau_D=1.0",
            "algorithm.learning_starts=16")
    torch_threads = torch.get_num_threads()
    try:
        for th in (1, 2):
            train(make_cfg(*base, f"threads={th}"), tmp_path / f"t{th}")
    finally:
        torch.set_num_threads(torch_threads)
    with h5py.File(tmp_path / "t1" / "checkpoint.h5") as a, \
            h5py.File(tmp_path / "t2" / "checkpoint.h5") as b:
        assert int(np.min(a["counters"]["updates"][()])) > 0
        for name in ("weights/layer0/W", "weights/layer3/b", "target/theta", "optim/m"):
            np.testing.assert_array_equal(a[name][()], b[name][()], err_msg=name)
        for col in a["metrics"]["episodes"]:
            np.testing.assert_array_equal(a["metrics"]["episodes"][col][()],
                                          b["metrics"]["episodes"][col][()], err_msg=col)


def test_resume_of_a_checkpoint_in_the_old_back_to_back_layout(tmp_path):
    """A checkpoint whose flat arrays have the layout from before the padding (the parts back
    to back) resumes to exactly what the same checkpoint in the aligned layout resumes to."""
    import shutil

    import h5py
    import numpy as np
    from conftest import make_cfg

    from pirl_cli.jobs.train import train

    base = ("progress=false", "num_seeds=2", "seed=8", "tau_D=1.0",
            "algorithm.learning_starts=16")
    train(make_cfg(*base, "episodes=6"), tmp_path / "a")
    shutil.copytree(tmp_path / "a", tmp_path / "b")
    net = EnsembleMLP(3, [32, 32, 32], 5, "tanh", [torch.Generator() for _ in range(2)])
    with h5py.File(tmp_path / "b" / "checkpoint.h5", "r+") as f:
        for name in ("target/theta", "optim/m", "optim/v"):
            flat = f[name][()]
            assert flat.shape == (2, net.num_params)
            dense = np.concatenate(
                [np.concatenate((flat[:, off:off + fi * fo], flat[:, ob:ob + fo]), axis=1)
                 for (off, fi, fo), ob in zip(net._shapes, net._bias_offsets, strict=True)],
                axis=1)
            assert dense.shape == (2, net.dense_params)
            del f[name]
            f.create_dataset(name, data=dense)
    for run in ("a", "b"):
        ov = [f"resume={tmp_path / run / 'checkpoint.h5'}", "episodes=12"]
        train(make_cfg(*ov), tmp_path / f"{run}2", overrides=ov)
    with h5py.File(tmp_path / "a2" / "checkpoint.h5") as a, \
            h5py.File(tmp_path / "b2" / "checkpoint.h5") as b:
        for name in ("weights/layer0/W", "target/theta", "optim/v"):
            np.testing.assert_array_equal(a[name][()], b[name][()], err_msg=name)
