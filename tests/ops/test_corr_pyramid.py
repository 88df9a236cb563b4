"""corr_pyramid: kernel vs reference, gradients, opcheck, errors, determinism."""

import math

import pytest
import torch
import torch.nn.functional as F

from raft_msf.ops import corr_pyramid, cpu_capability_scope, reference, reference_mode, supported_cpu_capabilities
from tests._testing import assert_close, gradcheck64


def _fmaps(b, c, h1, w1, h2, w2, dtype=torch.float32, permuted=False):
    if permuted:  # non-contiguous: channels-last storage
        f1 = torch.randn(b, h1, w1, c, dtype=dtype).permute(0, 3, 1, 2)
        f2 = torch.randn(b, h2, w2, c, dtype=dtype).permute(0, 3, 1, 2)
    else:
        f1 = torch.randn(b, c, h1, w1, dtype=dtype)
        f2 = torch.randn(b, c, h2, w2, dtype=dtype)
    return f1, f2


class TestCorrPyramid:
    @pytest.mark.parametrize("permuted", [False, True])
    @pytest.mark.parametrize("shape,levels", [((2, 5, 6, 9, 7, 11), 3), ((1, 3, 1, 1, 8, 8), 4), ((3, 4, 4, 5, 5, 4), 3)])
    def test_values_and_grads(self, dtype, permuted, shape, levels):
        f1, f2 = _fmaps(*shape, dtype=dtype, permuted=permuted)
        f1.requires_grad_()
        f2.requires_grad_()
        out = corr_pyramid(f1, f2, levels)
        ref = reference.corr_pyramid(f1, f2, levels)
        assert len(out) == levels
        for o, r in zip(out, ref):
            assert o.shape == r.shape and o.is_contiguous() and o.dtype == dtype
            assert_close(o, r, msg="forward")
        grads = [torch.randn_like(o) for o in out]
        g = torch.autograd.grad(out, (f1, f2), grads)
        gr = torch.autograd.grad(ref, (f1, f2), grads)
        for a, b in zip(g, gr):
            assert_close(a, b, scale=10)

    def test_default_scale_and_raft_formula(self):
        f1, f2 = _fmaps(1, 16, 4, 6, 4, 6)
        out = corr_pyramid(f1, f2, 2)
        c = torch.matmul(f1.view(1, 16, 24).transpose(1, 2), f2.view(1, 16, 24)) / math.sqrt(16)
        c = c.reshape(24, 1, 4, 6)
        assert_close(out[0], c[:, 0])
        assert_close(out[1], F.avg_pool2d(c, 2, 2)[:, 0])
        out16 = corr_pyramid(f1, f2, 1, scale=1 / 16)
        assert_close(out16[0], c[:, 0] * math.sqrt(16) / 16)

    def test_only_one_grad(self):
        f1, f2 = _fmaps(1, 3, 3, 4, 4, 4, dtype=torch.float64)
        f1.requires_grad_()
        out = corr_pyramid(f1, f2, 2)
        (g,) = torch.autograd.grad(sum(o.sum() for o in out), (f1,))
        (gr,) = torch.autograd.grad(sum(o.sum() for o in reference.corr_pyramid(f1, f2, 2)), (f1,))
        assert_close(g, gr)

    def test_empty_batch(self):
        f1, f2 = _fmaps(0, 4, 3, 3, 4, 4)
        out = corr_pyramid(f1, f2, 2)
        assert [tuple(o.shape) for o in out] == [(0, 4, 4), (0, 2, 2)]

    @pytest.mark.grad
    @pytest.mark.parametrize("seed", [0, 1, 2])
    def test_gradcheck(self, seed):
        torch.manual_seed(seed)
        f1, f2 = _fmaps(2, 3, 3, 4, 5, 4, dtype=torch.float64)
        f1.requires_grad_()
        f2.requires_grad_()
        assert gradcheck64(lambda a, b: tuple(corr_pyramid(a, b, 3, scale=0.7)), (f1, f2))

    @pytest.mark.parametrize("requires_grad", [False, True])
    def test_opcheck(self, requires_grad):
        f1, f2 = _fmaps(2, 3, 3, 4, 5, 6)
        f1.requires_grad_(requires_grad)
        f2.requires_grad_(requires_grad)
        torch.library.opcheck(torch.ops.raft_msf.corr_pyramid, (f1, f2, 2, 0.5))

    def test_determinism_and_threads(self, num_threads):
        f1, f2 = _fmaps(2, 8, 6, 7, 8, 9)
        a = corr_pyramid(f1, f2, 3)
        b = corr_pyramid(f1, f2, 3)
        assert all(torch.equal(x, y) for x, y in zip(a, b))
        torch.set_num_threads(1)
        c = corr_pyramid(f1, f2, 3)
        for x, y in zip(a, c):
            assert_close(x, y)

    @pytest.mark.parametrize("ref", [False, True])
    @pytest.mark.parametrize(
        "args,match",
        [
            ((torch.randn(2, 3, 4), torch.randn(2, 3, 4, 4), 1), r"fmap1 must be a 4-D \(B, C, H1, W1\) tensor, got 3-D"),
            ((torch.randn(2, 3, 4, 4), torch.randn(1, 3, 4, 4), 1), "same batch size, got 2 and 1"),
            ((torch.randn(1, 3, 4, 4), torch.randn(1, 5, 4, 4), 1), "same channel count, got 3 and 5"),
            ((torch.randn(1, 3, 4, 4), torch.randn(1, 3, 4, 4).double(), 1), "same dtype"),
            ((torch.randn(1, 3, 4, 4).int(), torch.randn(1, 3, 4, 4).int(), 1), "fmap1 must be float32 or float64"),
            ((torch.randn(1, 3, 4, 4), torch.randn(1, 3, 4, 4), 0), "num_levels must be >= 1, got 0"),
            ((torch.randn(1, 3, 4, 4), torch.randn(1, 3, 4, 4), 4), r"fmap2 is too small for num_levels = 4: its H2 x W2 = 4 x 4"),
        ],
    )
    def test_errors(self, args, match, ref):
        with reference_mode(ref), pytest.raises((ValueError, TypeError), match=match):
            corr_pyramid(*args)

    @pytest.mark.parametrize(
        "args,match",
        [
            ((torch.randn(2, 3, 4), torch.randn(2, 3, 4, 4), 1, 1.0), "fmap1 must be a 4-D"),
            ((torch.randn(1, 3, 4, 4), torch.randn(1, 5, 4, 4), 1, 1.0), "same channel count, got 3 and 5"),
            ((torch.randn(1, 3, 4, 4), torch.randn(1, 3, 4, 4), 0, 1.0), "num_levels must be >= 1, got 0"),
            ((torch.randn(1, 3, 4, 4), torch.randn(1, 3, 2, 9), 3, 1.0), "fmap2 is too small for num_levels = 3"),
        ],
    )
    def test_cpp_errors(self, args, match):
        with pytest.raises(RuntimeError, match=match):
            torch.ops.raft_msf.corr_pyramid(*args)


class TestCorrPyramidGemmIsa:
    """Every ISA copy of the float32 level-0 GEMM (csrc/ops/cpu/isa/corr_gemm_isa.h) against float64.

    The shapes cover the tile tails of every copy (H1*W1 and H2*W2 not multiples of 4, 6, 8 rows or
    8, 16, 32 columns), one channel, more channels than a packed panel's cache budget, more rows than
    one pooled block, a batch, and channels-last inputs."""

    SHAPES = [(1, 1, 1, 1, 1, 1), (1, 3, 5, 7, 3, 11), (2, 9, 9, 13, 10, 7), (1, 300, 3, 5, 6, 9),
              (1, 16, 19, 23, 17, 21), (2, 32, 12, 40, 16, 48)]

    @pytest.mark.parametrize("shape", SHAPES)
    @pytest.mark.parametrize("permuted", [False, True])
    def test_every_copy_matches_float64(self, shape, permuted):
        f1, f2 = _fmaps(*shape, permuted=permuted)
        levels = 2 if min(shape[4], shape[5]) >= 2 else 1
        ref = reference.corr_pyramid(f1.double(), f2.double(), levels, scale=0.3)
        for cap in supported_cpu_capabilities():
            with cpu_capability_scope(cap):
                out = corr_pyramid(f1, f2, levels, scale=0.3)
            for o, r in zip(out, ref):
                assert o.dtype == torch.float32 and o.shape == r.shape
                assert_close(o, r.float(), msg=f"{cap} copy")

    def test_every_copy_has_the_same_bits_on_1_and_2_threads(self, num_threads):
        f1, f2 = _fmaps(2, 40, 13, 29, 11, 37)
        for cap in supported_cpu_capabilities():
            with cpu_capability_scope(cap):
                torch.set_num_threads(2)
                a = corr_pyramid(f1, f2, 3)
                torch.set_num_threads(1)
                b = corr_pyramid(f1, f2, 3)
            assert all(torch.equal(x, y) for x, y in zip(a, b)), cap

    def test_channels_last_maps_give_the_contiguous_bits(self):
        f1, f2 = _fmaps(2, 24, 9, 13, 10, 7)
        cl1, cl2 = (f.contiguous(memory_format=torch.channels_last) for f in (f1, f2))
        assert not cl1.is_contiguous()
        for cap in supported_cpu_capabilities():
            with cpu_capability_scope(cap):
                a, b = corr_pyramid(f1, f2, 2), corr_pyramid(cl1, cl2, 2)
            assert all(torch.equal(x, y) for x, y in zip(a, b)), cap
