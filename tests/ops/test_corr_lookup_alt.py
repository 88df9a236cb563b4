"""corr_lookup_alt and AlternateCorrBlock: the volume-free lookup equals the pyramid lookup."""

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from raft_msf.ops import AlternateCorrBlock, CorrBlock, corr_lookup_alt, reference, reference_mode
from tests._testing import assert_close, gradcheck64, pixel_grid


def _inputs(b=2, c=6, h1=5, w1=7, h2=8, w2=9, dtype=torch.float32, spread=3.0, permuted=False):
    if permuted:
        f1 = torch.randn(b, h1, w1, c, dtype=dtype).permute(0, 3, 1, 2)
        f2 = torch.randn(b, h2, w2, c, dtype=dtype).permute(0, 3, 1, 2)
    else:
        f1 = torch.randn(b, c, h1, w1, dtype=dtype)
        f2 = torch.randn(b, c, h2, w2, dtype=dtype)
    coords = pixel_grid(b, h1, w1, dtype) + spread * torch.randn(b, 2, h1, w1, dtype=dtype)
    return f1, f2, coords


class TestCorrLookupAlt:
    @pytest.mark.parametrize("permuted", [False, True])
    @pytest.mark.parametrize("levels,radius", [(1, 0), (3, 2), (4, 1)])
    def test_values_and_grads(self, dtype, permuted, levels, radius):
        f1, f2, coords = _inputs(dtype=dtype, permuted=permuted)
        coords[0, 0, 0, 0] = float("nan")
        coords[1, 1, 1, 1] = float("inf")
        coords[0, 0, 2, 2] = 1e20
        for t in (f1, f2, coords):
            t.requires_grad_()
        out = corr_lookup_alt(f1, f2, coords, levels, radius)
        ref = reference.corr_lookup_alt(f1, f2, coords, levels, radius)
        assert out.shape == ref.shape and out.dtype == dtype
        assert torch.isfinite(out).all()
        assert_close(out, ref)
        g = torch.randn_like(out)
        ga = torch.autograd.grad(out, (f1, f2, coords), g)
        gr = torch.autograd.grad(ref, (f1, f2, coords), g)
        for a, b in zip(ga, gr):
            assert_close(a, b, scale=10)

    @pytest.mark.parametrize("need", [(True, False, False), (False, True, False), (False, False, True)])
    def test_partial_grads(self, need):
        f1, f2, coords = _inputs(dtype=torch.float64)
        inputs = [t.requires_grad_(n) for t, n in zip((f1, f2, coords), need)]
        wanted = [t for t, n in zip(inputs, need) if n]
        (g,) = torch.autograd.grad(corr_lookup_alt(f1, f2, coords, 2, 1).square().sum(), wanted)
        (gr,) = torch.autograd.grad(reference.corr_lookup_alt(f1, f2, coords, 2, 1).square().sum(), wanted)
        assert_close(g, gr)

    def test_scale_and_empty(self):
        f1, f2, coords = _inputs()
        assert_close(corr_lookup_alt(f1, f2, coords, 2, 1, scale=1 / 16), reference.corr_lookup_alt(f1, f2, coords, 2, 1, 1 / 16))
        f1, f2, coords = _inputs(b=0)
        f1.requires_grad_()
        out = corr_lookup_alt(f1, f2, coords, 2, 1)
        assert out.shape == (0, 18, 5, 7)
        out.sum().backward()
        assert f1.grad.shape == f1.shape

    @pytest.mark.grad
    @pytest.mark.parametrize("seed", [0, 1, 2])
    def test_gradcheck(self, seed):
        torch.manual_seed(seed)
        f1, f2, coords = _inputs(b=2, c=3, h1=2, w1=3, h2=4, w2=5, dtype=torch.float64, spread=1.5)
        coords = coords + 0.123
        for t in (f1, f2, coords):
            t.requires_grad_()
        assert gradcheck64(lambda a, b, c: corr_lookup_alt(a, b, c, 2, 1, 0.8), (f1, f2, coords))

    @pytest.mark.parametrize("requires_grad", [False, True])
    def test_opcheck(self, requires_grad):
        f1, f2, coords = _inputs(b=2, c=3, h1=3, w1=4, h2=4, w2=5)
        for t in (f1, f2, coords):
            t.requires_grad_(requires_grad)
        torch.library.opcheck(torch.ops.raft_msf.corr_lookup_alt, (f1, f2, coords, 2, 1, 0.5))

    def test_determinism_and_threads(self, num_threads):
        f1, f2, coords = _inputs(b=2, c=16, h1=10, w1=12, h2=10, w2=12)
        f1.requires_grad_()
        f2.requires_grad_()
        g = torch.randn(2, 4 * 25, 10, 12)

        def run():
            out = corr_lookup_alt(f1, f2, coords, 4, 2)
            return (out, *torch.autograd.grad(out, (f1, f2), g))

        a, b = run(), run()
        assert all(torch.equal(x, y) for x, y in zip(a, b))
        torch.set_num_threads(1)
        c = run()
        for x, y in zip(a, c):
            assert_close(x, y)

    @pytest.mark.parametrize("ref", [False, True])
    @pytest.mark.parametrize(
        "make,match",
        [
            (lambda f1, f2, c: (f1, f2, c[:, :, :-1]), r"coords must have shape \(B, 2, H1, W1\) = \(2, 2, 5, 7\)"),
            (lambda f1, f2, c: (f1, f2[:, :3], c), "same channel count, got 6 and 3"),
            (lambda f1, f2, c: (f1, f2, c, 0), "num_levels must be >= 1, got 0"),
            (lambda f1, f2, c: (f1, f2, c, 5), "fmap2 is too small for num_levels = 5"),
            (lambda f1, f2, c: (f1, f2, c, 2, -1), "radius must be >= 0, got -1"),
            (lambda f1, f2, c: (f1, f2, c.double()), "fmap1 and coords must have the same dtype"),
        ],
    )
    def test_errors(self, make, match, ref):
        f1, f2, coords = _inputs()
        with reference_mode(ref), pytest.raises((ValueError, TypeError), match=match):
            corr_lookup_alt(*make(f1, f2, coords))

    def test_cpp_errors(self):
        f1, f2, coords = _inputs()
        with pytest.raises(RuntimeError, match=r"coords must have shape \(B, 2, H1, W1\)"):
            torch.ops.raft_msf.corr_lookup_alt(f1, f2, coords[:, :, 1:], 2, 1, 1.0)
        with pytest.raises(RuntimeError, match="radius must be >= 0, got -1"):
            torch.ops.raft_msf.corr_lookup_alt(f1, f2, coords, 2, -1, 1.0)
        with pytest.raises(RuntimeError, match="fmap2 is too small for num_levels = 6"):
            torch.ops.raft_msf.corr_lookup_alt(f1, f2, coords, 6, 1, 1.0)

    @settings(max_examples=20, deadline=None)
    @given(
        b=st.integers(0, 2), c=st.integers(1, 5), h1=st.integers(1, 5), w1=st.integers(1, 5),
        h2=st.integers(1, 9), w2=st.integers(1, 9), radius=st.integers(0, 3), levels=st.integers(1, 4),
        spread=st.sampled_from([0.0, 2.0, 40.0, 1e8]), seed=st.integers(0, 2**16),
    )
    def test_fuzz(self, b, c, h1, w1, h2, w2, radius, levels, spread, seed):
        levels = min(levels, min(h2, w2).bit_length())
        torch.manual_seed(seed)
        f1, f2, coords = _inputs(b, c, h1, w1, h2, w2, spread=spread)
        out = corr_lookup_alt(f1, f2, coords, levels, radius)
        assert_close(out, reference.corr_lookup_alt(f1, f2, coords, levels, radius), scale=10)


class TestAlternateCorrBlock:
    def test_same_as_corr_block(self):
        f1 = torch.randn(2, 8, 6, 8, requires_grad=True)
        f2 = torch.randn(2, 8, 6, 8, requires_grad=True)
        coords = pixel_grid(2, 6, 8) + 2 * torch.randn(2, 2, 6, 8)
        alt, full = AlternateCorrBlock(f1, f2, 3, 2), CorrBlock(f1, f2, 3, 2)
        assert alt.out_channels == full.out_channels == 75
        a, b = alt(coords), full(coords)
        assert_close(a, b)
        g = torch.randn_like(a)
        for x, y in zip(torch.autograd.grad(a, (f1, f2), g), torch.autograd.grad(b, (f1, f2), g)):
            assert_close(x, y, scale=10)
