"""The kernels' buffer cache: big outputs reuse dead outputs' storage, never their values."""

import math
import os
import subprocess
import sys
import threading

import pytest
import torch

from raft_msf import ops
from raft_msf.ops import reference
from tests._testing import assert_close

#: Blocks from this size up go through the cache (csrc/ops/cpu/buffer_cache.h).
MIN_CACHED_BYTES = 8 << 20


def _fmaps(h2: int, w2: int, seed: int = 0):
    """fmap1 with 24576 queries, fmap2 (h2, w2): level 0 is 24576 * h2 * w2 floats."""
    g = torch.Generator().manual_seed(seed)
    return torch.randn(1, 8, 128, 192, generator=g), torch.randn(1, 8, h2, w2, generator=g)


def _poison(shapes):
    """Fill the cache with NaN blocks of these shapes (float32), as dead outputs leave them."""
    f1, f2 = _fmaps(*shapes)
    for t in ops.corr_pyramid(f1, f2, 1):
        t.fill_(math.nan)


@pytest.fixture(autouse=True)
def _fresh_cache():
    ops.empty_cache()
    yield
    ops.empty_cache()


def test_pyramid_reuses_a_dead_pyramids_storage_and_overwrites_it():
    f1, f2 = _fmaps(16, 16)
    first = ops.corr_pyramid(f1, f2, 2)
    assert first[0].nbytes >= MIN_CACHED_BYTES
    ptr, want = first[0].data_ptr(), [t.clone() for t in first]
    for t in first:
        t.fill_(math.nan)
    del first, t
    assert ops.cached_bytes() >= want[0].nbytes
    again = ops.corr_pyramid(f1, f2, 2)
    assert again[0].data_ptr() == ptr
    assert all(torch.equal(a, b) for a, b in zip(again, want))
    for a, b in zip(again, reference.corr_pyramid(f1, f2, 2)):
        assert_close(a, b)


def test_lookup_output_and_level_gradients_from_poisoned_blocks():
    f1, f2 = _fmaps(16, 16)
    g = torch.Generator().manual_seed(1)
    coords = torch.rand(1, 2, 128, 192, generator=g) * 18 - 1
    pyramid = [t.requires_grad_() for t in ops.corr_pyramid(f1, f2, 2)]
    radius = 3
    out_bytes = pyramid[0].shape[0] * 2 * (2 * radius + 1) ** 2 * 4
    assert out_bytes >= MIN_CACHED_BYTES
    _poison((16, 16))  # NaN blocks of the level shapes: the level gradients take them
    first = ops.corr_lookup(pyramid, coords, radius)
    first.detach().fill_(math.nan)  # and this block the next lookup's output
    del first
    out = ops.corr_lookup(pyramid, coords, radius)
    grad = torch.randn(out.shape, generator=g)
    got = torch.autograd.grad(out, pyramid, grad)
    ref_pyramid = [t.detach().clone().requires_grad_() for t in pyramid]
    ref = reference.corr_lookup(ref_pyramid, coords, radius)
    assert_close(out, ref)
    for a, b in zip(got, torch.autograd.grad(ref, ref_pyramid, grad)):
        assert torch.isfinite(a).all()
        assert_close(a, b)


def _run_poisoned_twice(fn):
    """fn() -> tensors; run it, fill every output with NaN, free them, and run again (the second
    run's big outputs take those blocks)."""
    for t in fn():
        t.fill_(math.nan)
    return fn()


def test_1d_pyramid_lookup_and_level_gradients_from_poisoned_blocks():
    g = torch.Generator().manual_seed(2)
    f1, f2 = torch.randn(1, 8, 256, 256, generator=g), torch.randn(1, 8, 256, 256, generator=g)
    coords = torch.rand(1, 1, 256, 256, generator=g) * 270 - 7
    radius, levels = 8, 4
    grad = torch.randn(1, levels * (2 * radius + 1), 256, 256, generator=g)
    assert grad.nbytes >= MIN_CACHED_BYTES

    def run():
        pyramid = [t.requires_grad_() for t in ops.corr1d_pyramid(f1, f2, levels)]
        out = ops.corr1d_lookup(pyramid, coords, radius)
        grads = torch.autograd.grad(out, pyramid, grad)
        return [t.detach() for t in pyramid] + [out.detach()] + list(grads)

    got = _run_poisoned_twice(run)
    ref_pyramid = [t.requires_grad_() for t in reference.corr1d_pyramid(f1, f2, levels)]
    ref_out = reference.corr1d_lookup(ref_pyramid, coords, radius)
    want = [t.detach() for t in ref_pyramid] + [ref_out.detach()] + list(torch.autograd.grad(ref_out, ref_pyramid, grad))
    for a, b in zip(got, want):
        assert torch.isfinite(a).all()
        assert_close(a, b)


def test_small_outputs_are_not_cached():
    f1, f2 = _fmaps(4, 4)  # level 0: 1.5 MiB
    ops.corr_pyramid(f1, f2, 1)
    assert ops.cached_bytes() == 0


def test_empty_cache_frees_idle_blocks_only():
    f1, f2 = _fmaps(16, 16)
    keep = ops.corr_pyramid(f1, f2, 1)
    ops.corr_pyramid(f1, f2, 1)  # dies at once
    assert ops.cached_bytes() == keep[0].nbytes
    ops.empty_cache()
    assert ops.cached_bytes() == 0
    assert_close(keep[0], reference.corr_pyramid(f1, f2, 1)[0])  # a live tensor keeps its block


def test_a_block_freed_on_another_thread_returns_to_the_cache():
    f1, f2 = _fmaps(16, 16)
    box = [ops.corr_pyramid(f1, f2, 1)]
    nbytes = box[0][0].nbytes
    worker = threading.Thread(target=box.clear)
    worker.start()
    worker.join()
    assert ops.cached_bytes() == nbytes


_CHILD = r"""
import sys, torch
from raft_msf import ops
g = torch.Generator().manual_seed(0)
f1, f2 = torch.randn(1, 8, 128, 192, generator=g), torch.randn(1, 8, 16, 16, generator=g)
coords = torch.rand(1, 2, 128, 192, generator=g) * 18 - 1
outs = []
for _ in range(2):  # the second pass reuses whatever the first left in the cache
    pyramid = ops.corr_pyramid(f1, f2, 2)
    outs = [p.clone() for p in pyramid] + [ops.corr_lookup(pyramid, coords, 3).clone()]
    del pyramid
print(ops.cached_bytes())
torch.save(outs, sys.argv[1])
"""


def _child(tmp_path, limit):
    env = {k: v for k, v in os.environ.items() if k != "RAFT_MSF_BUFFER_CACHE_MIB"}
    if limit is not None:
        env["RAFT_MSF_BUFFER_CACHE_MIB"] = limit
    path = tmp_path / f"out_{limit}.pt"
    res = subprocess.run([sys.executable, "-c", _CHILD, str(path)], env=env, capture_output=True, text=True,
                         timeout=120)
    return res, path


def test_cache_limit_from_the_environment_changes_no_value(tmp_path):
    """RAFT_MSF_BUFFER_CACHE_MIB bounds the idle bytes (0: no cache) and never changes a bit."""
    results, idle = {}, {}
    for limit in ("0", "30", None):
        res, path = _child(tmp_path, limit)
        assert res.returncode == 0, res.stdout + res.stderr
        idle[limit] = int(res.stdout.split()[-1])
        results[limit] = torch.load(path)
    assert idle["0"] == 0
    # cached blocks: level 0 (24 MiB) and the lookup output (9.2 MiB); level 1 (6 MiB) is too small
    assert 0 < idle["30"] <= 30 << 20  # one of them
    assert idle[None] > 30 << 20  # both, under the default 512 MiB
    for limit in ("30", None):
        assert all(torch.equal(a, b) for a, b in zip(results["0"], results[limit]))


@pytest.mark.parametrize("value", ["-1", "lots", "1.5", str(2**31)])
def test_invalid_cache_limit_is_a_clear_error(tmp_path, value):
    res, _ = _child(tmp_path, value)
    assert res.returncode != 0
    assert "RAFT_MSF_BUFFER_CACHE_MIB must be an integer in [0, 2^30] (MiB)" in res.stderr
    assert f"got '{value}'" in res.stderr


def test_a_cached_output_resizes_like_an_at_empty_result():
    """buffer_cache.h: the same result as at::empty, so resize_ works (it grows into a new allocation)."""
    f1, f2 = _fmaps(16, 16)
    level0 = ops.corr_pyramid(f1, f2, 1)[0]
    assert level0.nbytes >= MIN_CACHED_BYTES
    want = level0.clone()
    ptr = level0.data_ptr()
    level0.resize_(want.numel() // 2)  # shrinking keeps the block
    assert level0.data_ptr() == ptr and torch.equal(level0, want.flatten()[: want.numel() // 2])
    level0.resize_(want.numel() + 4096)  # growing moves the values into a new block
    assert torch.equal(level0[: want.numel() // 2], want.flatten()[: want.numel() // 2])
    assert ops.cached_bytes() >= want.nbytes  # the old block went back to the cache
    level0.resize_(want.shape)
    assert level0.shape == want.shape and level0.is_contiguous()
