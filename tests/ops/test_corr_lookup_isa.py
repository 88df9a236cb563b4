"""Every ISA copy of the vectorised float32 lookup kernels (2-D and 1-D) against the pure-torch reference.

Each capability this host supports is forced in turn (raft_msf.ops.cpu_capability_scope);
unsupported ones are skipped, so a host with AVX-512 runs all three copies.
"""

import os
import subprocess
import sys

import pytest
import torch

from raft_msf.ops import (
    CorrBlock,
    CorrBlock1D,
    corr1d_lookup,
    corr_lookup,
    cpu_capability,
    cpu_capability_scope,
    reference,
    set_cpu_capability,
    supported_cpu_capabilities,
)
from raft_msf.ops._isa import CAPABILITIES
from tests._testing import assert_close, pixel_grid

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))




def _case(b, c, h1, w1, h2, w2, levels, spread, seed=0):
    g = torch.Generator().manual_seed(seed)
    f1 = torch.randn(b, c, h1, w1, generator=g)
    f2 = torch.randn(b, c, h2, w2, generator=g)
    pyramid = reference.corr_pyramid(f1, f2, levels)
    coords = pixel_grid(b, h1, w1) * torch.tensor([w2 / w1, h2 / h1]).view(1, 2, 1, 1)
    coords = coords + spread * torch.randn(b, 2, h1, w1, generator=g)
    return pyramid, coords


def _compare(pyramid, coords, radius):
    pyramid = [p.detach().requires_grad_() for p in pyramid]
    coords = coords.detach().requires_grad_()
    out = corr_lookup(pyramid, coords, radius)
    ref = reference.corr_lookup(pyramid, coords, radius)
    assert torch.isfinite(out).all()
    assert_close(out, ref, scale=5)
    g = torch.randn_like(out)
    got = torch.autograd.grad(out, [*pyramid, coords], g)
    want = torch.autograd.grad(ref, [*pyramid, coords], g)
    for a, b in zip(got, want):
        assert torch.isfinite(a).all()
        assert_close(a, b, scale=20)


# (B, C, H1, W1, H2, W2, levels, spread, radius): tile tails (H1*W1 not a multiple of the
# tile), K > 16 lanes (radius 8), radius 0, windows mostly outside, size-1 levels.
CASES = [
    (2, 5, 6, 7, 8, 9, 3, 4.0, 3),
    (1, 4, 9, 13, 24, 40, 3, 2.0, 4),
    (2, 3, 5, 23, 9, 40, 2, 3.0, 8),
    (1, 3, 4, 5, 6, 7, 2, 1.0, 0),
    (1, 3, 7, 9, 12, 16, 2, 30.0, 2),
    (1, 4, 3, 3, 8, 8, 4, 1.0, 2),
]


@pytest.mark.parametrize("case", CASES, ids=lambda c: "B{}C{}_{}x{}_to_{}x{}_L{}_s{}_r{}".format(*c))
def test_matches_reference(isa, case):
    *shape, radius = case
    pyramid, coords = _case(*shape)
    _compare(pyramid, coords, radius)


def test_nan_inf_far_and_border(isa):
    pyramid, coords = _case(2, 4, 6, 7, 10, 12, 3, 3.0)
    coords[0, 0, 0, 0] = float("nan")
    coords[0, 1, 1, 1] = float("inf")
    coords[1, 0, 2, 2] = -float("inf")
    coords[1, 1, 3, 3] = 1e30
    coords[0, 0, 4, 4] = -1e9
    coords[1, 0, 5, 5] = 12.7  # window partly right of the map
    coords[0, 1, 5, 6] = -5.5  # partly above
    coords[1, 0, 0, 6] = -6.9  # only the last lattice column inside (r = 2: margin r + 2)
    _compare(pyramid, coords, 2)
    out = corr_lookup(pyramid, coords, 2)
    assert (out[0, :, 0, 0] == 0).all() and (out[1, :, 3, 3] == 0).all()


def test_size_one_levels(isa):
    pyramid, coords = _case(1, 3, 3, 4, 8, 8, 4, 1.0)
    assert pyramid[-1].shape[-2:] == (1, 1)
    _compare(pyramid, coords, 3)


def test_coords_only_and_pyramid_only_backward(isa):
    pyramid, coords = _case(1, 4, 6, 9, 10, 12, 2, 2.0)
    g = torch.randn(1, 2 * 25, 6, 9)
    ref_levels, ref_coords = torch.ops.raft_msf._corr_lookup_backward(g, pyramid, coords, 2, True, True)
    levels, _ = torch.ops.raft_msf._corr_lookup_backward(g, pyramid, coords, 2, True, False)
    _, gc = torch.ops.raft_msf._corr_lookup_backward(g, pyramid, coords, 2, False, True)
    assert all(torch.equal(a, b) for a, b in zip(levels, ref_levels))
    assert torch.equal(gc, ref_coords)


def test_deterministic_and_thread_independent(isa, num_threads):
    pyramid, coords = _case(2, 4, 12, 13, 16, 18, 3, 3.0)
    pyramid = [p.requires_grad_() for p in pyramid]
    coords.requires_grad_()
    g = torch.randn(2, 3 * 49, 12, 13)

    def run():
        out = corr_lookup(pyramid, coords, 3)
        return (out, *torch.autograd.grad(out, [*pyramid, coords], g))

    a, b = run(), run()
    assert all(torch.equal(x, y) for x, y in zip(a, b))
    torch.set_num_threads(1)
    c = run()
    assert all(torch.equal(x, y) for x, y in zip(a, c))


def test_corr_block_training_path(isa):
    torch.manual_seed(0)
    f1 = torch.randn(1, 8, 6, 10, requires_grad=True)
    f2 = torch.randn(1, 8, 6, 10, requires_grad=True)
    coords = (pixel_grid(1, 6, 10) + 2 * torch.randn(1, 2, 6, 10)).requires_grad_()
    block = CorrBlock(f1, f2, 2, 2)
    out = block(coords)
    ref = reference.corr_lookup(reference.corr_pyramid(f1, f2, 2), coords, 2)
    assert_close(out, ref, scale=5)
    g = torch.randn_like(out)
    for a, b in zip(torch.autograd.grad(out, [f1, f2, coords], g), torch.autograd.grad(ref, [f1, f2, coords], g)):
        assert_close(a, b, scale=20)


# (B, C, H, W1, W2, levels, spread, radius): tile tails (H*W1 not a multiple of the tile or
# of 16), K > 16 lanes (radius 9), radius 0, windows mostly outside, size-1 levels.
CASES_1D = [
    (2, 5, 3, 23, 40, 3, 4.0, 4),
    (1, 4, 7, 19, 64, 4, 2.0, 9),
    (1, 3, 2, 5, 8, 2, 1.0, 0),
    (2, 3, 3, 9, 12, 2, 30.0, 2),
    (1, 4, 1, 7, 8, 4, 1.0, 3),
]


def _case_1d(b, c, h, w1, w2, levels, spread, seed=0):
    g = torch.Generator().manual_seed(seed)
    f1 = torch.randn(b, c, h, w1, generator=g)
    f2 = torch.randn(b, c, h, w2, generator=g)
    pyramid = reference.corr1d_pyramid(f1, f2, levels)
    x = torch.arange(w1, dtype=torch.float32).view(1, 1, 1, w1) * (w2 / w1)
    coords = (x + spread * torch.randn(b, 1, h, w1, generator=g)).expand(b, 1, h, w1).contiguous()
    return f1, f2, pyramid, coords


@pytest.mark.parametrize("case", CASES_1D, ids=lambda c: "B{}C{}_{}x{}_to_{}_L{}_s{}_r{}".format(*c))
def test_corr1d_matches_reference(isa, case):
    *shape, radius = case
    _, _, pyramid, coords = _case_1d(*shape)
    coords[0, 0, 0, :3] = torch.tensor([float("nan"), float("inf"), -1e30])
    out = corr1d_lookup(pyramid, coords, radius)
    ref = reference.corr1d_lookup(pyramid, coords, radius)
    assert torch.isfinite(out).all()
    assert_close(out, ref, scale=5)
    assert (out[0, :, 0, :3] == 0).all()


def test_corr1d_deterministic_and_thread_independent(isa, num_threads):
    f1, f2, pyramid, coords = _case_1d(2, 4, 5, 37, 48, 3, 3.0)
    a, b = corr1d_lookup(pyramid, coords, 3), corr1d_lookup(pyramid, coords, 3)
    torch.set_num_threads(1)
    c = corr1d_lookup(pyramid, coords, 3)
    assert torch.equal(a, b) and torch.equal(a, c)


def test_corr_block_1d_training_path(isa):
    f1, f2, _, coords = _case_1d(1, 8, 4, 21, 24, 3, 2.0)
    f1.requires_grad_()
    f2.requires_grad_()
    out = CorrBlock1D(f1, f2, 3, 2)(coords)
    ref = reference.corr1d_lookup(reference.corr1d_pyramid(f1, f2, 3), coords, 2)
    assert_close(out, ref, scale=5)
    g = torch.randn_like(out)
    for a, b in zip(torch.autograd.grad(out, [f1, f2], g), torch.autograd.grad(ref, [f1, f2], g)):
        assert_close(a, b, scale=20)


def test_capability_api():
    supported = supported_cpu_capabilities()
    assert supported[0] == "baseline" and set(supported) <= set(CAPABILITIES)
    before = cpu_capability()
    if not os.environ.get("RAFT_MSF_ISA"):
        assert before == supported[-1]  # the best one is the default
    with cpu_capability_scope("baseline"):
        assert cpu_capability() == "baseline"
    assert cpu_capability() == before
    with pytest.raises(ValueError, match="unknown CPU capability 'sse9'"):
        set_cpu_capability("sse9")
    with pytest.raises(RuntimeError, match="unknown CPU capability 'sse9'"):
        torch.ops.raft_msf._set_cpu_capability("sse9")
    for name in set(CAPABILITIES) - set(supported):
        with pytest.raises(RuntimeError, match="not supported"):
            set_cpu_capability(name)


def _import_with_isa(value):
    env = dict(os.environ, RAFT_MSF_ISA=value)
    code = "import raft_msf.ops as o; print(o.cpu_capability())"
    return subprocess.run([sys.executable, "-c", code], cwd=ROOT, env=env, capture_output=True, text=True, timeout=300)


def test_environment_forces_a_capability():
    res = _import_with_isa("baseline")
    assert res.returncode == 0, res.stderr
    assert res.stdout.strip() == "baseline"
    res = _import_with_isa("sse9")
    assert res.returncode != 0
    assert "RAFT_MSF_ISA=sse9" in res.stderr and "unknown CPU capability" in res.stderr
