"""raft_msf.ops.convex_upsample: RAFT's convex upsampling, the C++ kernel against the reference.

Kornia-style layout: smoke, shapes and cardinality, exceptions, gradcheck, opcheck, values against
the reference (``raft_msf.ops.reference.convex_upsample``) and against an independent float64
formula written here. Every ISA copy of the float32 kernel this host supports is forced in turn
(the ``isa`` fixture of tests/conftest.py).

Tolerance: an output is a convex combination of 9 values of x, so a correct kernel differs from
the reference by a few ulp of max|x| (measured: <= 2 ulp for the reference against float64, and
~6 ulp for an exp with 20-ulp errors). ``assert_convex_close`` allows 5e-6 * max|x| (~40 ulp)
in float32; ``test_tolerance_accepts_rounding_and_rejects_wrong_weights`` proves that a plain
(not max-subtracted) exp on logits ~80 passes it while a swapped (i, j) order, a transposed 3x3
order, the other padding or one weight off by 1e-4 fails it.
"""

from __future__ import annotations

import math

import pytest
import torch
import torch.nn.functional as F

from raft_msf.ops import convex_upsample, reference, reference_mode

from tests._testing import gradcheck64

DTYPES = [torch.float32, torch.float64]
PADDINGS = ["zeros", "replicate"]
FACTORS = [1, 2, 3, 4, 8]
# (B, C, h, w): 1x1, 1x7 and 2x3 maps (every pixel on the border), batch 1 and 3, C = 1, 4, 5
SHAPES = [(1, 1, 1, 1), (1, 4, 1, 7), (3, 5, 2, 3), (3, 1, 4, 5), (1, 4, 7, 1)]
# atol of an output, relative to max|x| (rtol 0): see the module docstring
CONVEX_TOL = {torch.float32: 5e-6, torch.float64: 1e-13}
GRAD_TOL = {torch.float32: dict(rtol=1e-4, atol=1e-5), torch.float64: dict(rtol=1e-10, atol=1e-12)}

EMPTY_SHAPES = [(0, 3, 4, 5), (2, 0, 4, 5), (2, 3, 0, 5), (2, 3, 4, 0), (0, 0, 0, 0)]

_ids = lambda s: "B{}C{}_{}x{}".format(*s)  # noqa: E731
_fids = lambda s: "B{}C{}_{}x{}_f{}".format(*s)  # noqa: E731




# ------------------------------------------------------------------------------------------------
# helpers
# ------------------------------------------------------------------------------------------------


def case(b, c, h, w, factor, dtype=torch.float32, seed=0, logit_scale=3.0):
    """x ~ N(0, 1) (B, C, h, w) and logits ~ U(-logit_scale, logit_scale) (B, 9 f^2, h, w)."""
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(b, c, h, w, generator=g, dtype=dtype)
    mask = logit_scale * (2 * torch.rand(b, 9 * factor * factor, h, w, generator=g, dtype=dtype) - 1)
    return x, mask


def direct(x, mask, factor, padding):
    """The spec written out in float64, independent of the reference:
    out[b, c, f y + i, f x + j] = sum_k softmax_k(mask[b, k f^2 + i f + j, y, x]) * x_pad[b, c, y + ky, x + kx]."""
    b, c, h, w = x.shape
    x, mask = x.double(), mask.double()
    weights = mask.reshape(b, 9, factor, factor, h, w).softmax(1)  # (B, k, i, j, y, x)
    xp = F.pad(x, (1, 1, 1, 1), mode="replicate" if padding == "replicate" else "constant")
    out = x.new_zeros(b, c, h, factor, w, factor)  # (B, C, y, i, x, j)
    for k in range(9):
        ky, kx = divmod(k, 3)
        out += weights[:, k].permute(0, 3, 1, 4, 2)[:, None] * xp[:, :, ky:ky + h, kx:kx + w][:, :, :, None, :, None]
    return out.reshape(b, c, h * factor, w * factor)


def _scale(x: torch.Tensor) -> float:
    finite = x[torch.isfinite(x)]
    return max(finite.abs().max().item(), 1e-30) if finite.numel() else 1.0


def assert_convex_close(actual, expected, x, msg=""):
    """|actual - expected| <= CONVEX_TOL * max|x| (finite x); NaNs in the same places."""
    assert actual.shape == expected.shape, (actual.shape, expected.shape)
    atol = CONVEX_TOL[actual.dtype] * _scale(x)
    torch.testing.assert_close(actual, expected.to(actual.dtype), rtol=0, atol=atol, equal_nan=True, msg=msg or None)


def assert_grad_close(actual, expected, msg=""):
    tol = dict(GRAD_TOL[actual.dtype])
    tol["atol"] *= max(_scale(expected), 1.0)  # of the finite values (NaNs must match in place)
    torch.testing.assert_close(actual, expected, equal_nan=True, msg=msg or None, **tol)


def grads(fn, x, mask, factor, padding, seed=1, which=(True, True)):
    """Output of fn and the gradients of <out, g> (g random) with respect to the inputs marked in which."""
    leaves = [t.detach().clone().requires_grad_(w) for t, w in zip((x, mask), which)]
    out = fn(*leaves, factor, padding)
    g = torch.randn(out.shape, generator=torch.Generator().manual_seed(seed), dtype=out.dtype)
    wanted = [t for t in leaves if t.requires_grad]
    return out.detach(), torch.autograd.grad(out, wanted, g)


def layout(t, kind):
    """The same values of a (B, C, h, w) tensor in another memory layout (a view where possible)."""
    if kind == "contiguous":
        return t.contiguous()
    if kind == "channels_last":
        out = t.contiguous(memory_format=torch.channels_last)
        assert out.is_contiguous(memory_format=torch.channels_last)
        return out
    if kind == "transposed":  # h and w swapped in memory: a permuted view
        return t.transpose(-1, -2).contiguous().transpose(-1, -2)
    if kind == "permuted":  # (h, B, w, C) in memory
        return t.permute(2, 0, 3, 1).contiguous().permute(1, 3, 0, 2)
    if kind == "sliced":  # every other channel of a tensor twice as deep
        big = torch.empty(t.shape[0], 2 * t.shape[1], *t.shape[2:], dtype=t.dtype).fill_(math.nan)
        big[:, ::2] = t
        return big[:, ::2]
    raise AssertionError(kind)


# ------------------------------------------------------------------------------------------------
# smoke, shapes, cardinality
# ------------------------------------------------------------------------------------------------


class TestConvexUpsampleShapes:
    def test_smoke(self):
        x, mask = case(2, 3, 4, 5, 8)
        out = convex_upsample(x, mask)
        assert out.shape == (2, 3, 32, 40) and out.dtype == torch.float32 and out.is_contiguous()
        assert torch.equal(out, convex_upsample(x, mask, 8, "zeros"))  # the defaults
        assert torch.isfinite(out).all()

    @pytest.mark.parametrize("dtype", DTYPES)
    @pytest.mark.parametrize("factor", FACTORS)
    @pytest.mark.parametrize("shape", SHAPES, ids=_ids)
    def test_cardinality(self, shape, factor, dtype):
        b, c, h, w = shape
        x, mask = case(b, c, h, w, factor, dtype)
        for padding in PADDINGS:
            out = convex_upsample(x, mask, factor, padding)
            assert out.shape == (b, c, factor * h, factor * w) and out.dtype == dtype and out.is_contiguous()

    @pytest.mark.parametrize("forced_reference", [False, True])
    @pytest.mark.parametrize("dtype", DTYPES)
    @pytest.mark.parametrize("shape", EMPTY_SHAPES, ids=_ids)
    def test_empty(self, shape, dtype, forced_reference):
        b, c, h, w = shape
        x, mask = torch.randn(b, c, h, w, dtype=dtype), torch.randn(b, 9 * 4, h, w, dtype=dtype)
        with reference_mode(forced_reference):
            for padding in PADDINGS:
                out = convex_upsample(x, mask, 2, padding)
                assert out.shape == (b, c, 2 * h, 2 * w) and out.dtype == dtype and out.is_contiguous()

    @pytest.mark.parametrize("forced_reference", [False, True])
    @pytest.mark.parametrize("shape", EMPTY_SHAPES, ids=_ids)
    def test_empty_backward(self, shape, forced_reference):
        b, c, h, w = shape
        x = torch.randn(b, c, h, w, dtype=torch.float64, requires_grad=True)
        mask = torch.randn(b, 9 * 4, h, w, dtype=torch.float64, requires_grad=True)
        with reference_mode(forced_reference):
            for padding in PADDINGS:
                out = convex_upsample(x, mask, 2, padding)
                gx, gm = torch.autograd.grad(out.sum(), (x, mask), allow_unused=True, materialize_grads=True)
                assert gx.shape == x.shape and gm.shape == mask.shape
                assert torch.equal(gm, torch.zeros_like(mask))  # no output uses the mask

    def test_meta_tensors(self):
        x = torch.empty(2, 3, 5, 7, device="meta")
        mask = torch.empty(2, 9 * 9, 5, 7, device="meta")
        for replicate in (False, True):
            out = torch.ops.raft_msf.convex_upsample(x, mask, 3, replicate)
            assert out.shape == (2, 3, 15, 21) and out.device.type == "meta" and out.is_contiguous()
        out = convex_upsample(x, mask, 3, "replicate")  # another device: the reference path
        assert out.shape == (2, 3, 15, 21) and out.device.type == "meta"

    @pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")
    def test_cuda_takes_the_reference(self):
        x, mask = case(2, 3, 4, 6, 8, seed=2)
        for padding in PADDINGS:
            out = convex_upsample(x.cuda(), mask.cuda(), 8, padding)
            assert out.device.type == "cuda" and out.is_contiguous()
            assert_convex_close(out.cpu(), convex_upsample(x, mask, 8, padding), x)

    def test_model_convex_upsample_runs_the_op(self):
        from raft_msf.model import convex_upsample as model_convex_upsample

        x, mask = case(2, 3, 4, 6, 8, seed=1)
        for padding in PADDINGS:
            assert torch.equal(model_convex_upsample(x, mask, 8, padding), convex_upsample(x, mask, 8, padding))


# ------------------------------------------------------------------------------------------------
# exceptions
# ------------------------------------------------------------------------------------------------


def _args(factor=2, b=2, c=3, h=4, w=5, dtype=torch.float32):
    return torch.randn(b, c, h, w, dtype=dtype), torch.randn(b, 9 * factor * factor, h, w, dtype=dtype)


BAD_CASES = {
    "mask channels": (lambda: (*_args(8)[:1], torch.zeros(2, 64, 4, 5), 8, "zeros"), "mask must have shape"),
    "mask channels of another factor": (lambda: (*_args(2), 3, "zeros"), "mask must have shape"),
    "mask height": (lambda: (_args()[0], torch.zeros(2, 36, 3, 5), 2, "zeros"), "mask must have shape"),
    "mask width": (lambda: (_args()[0], torch.zeros(2, 36, 4, 6), 2, "zeros"), "mask must have shape"),
    "mask batch": (lambda: (_args()[0], torch.zeros(1, 36, 4, 5), 2, "zeros"), "mask must have shape"),
    "mask 3-D": (lambda: (_args()[0], torch.zeros(36, 4, 5), 2, "zeros"), "mask must have shape"),
    "padding reflect": (lambda: (*_args(), 2, "reflect"), "padding must be one of"),
    "padding None": (lambda: (*_args(), 2, None), "padding must be one of"),
    "factor 0": (lambda: (_args()[0], torch.zeros(2, 0, 4, 5), 0, "zeros"), "factor"),
    "factor -1": (lambda: (_args()[0], torch.zeros(2, 9, 4, 5), -1, "zeros"), "factor"),
    "x 3-D": (lambda: (torch.zeros(3, 4, 5), torch.zeros(1, 36, 4, 5), 2, "zeros"), "x must be a 4-D"),
    "x 5-D": (lambda: (torch.zeros(1, 2, 3, 4, 5), torch.zeros(1, 36, 4, 5), 2, "zeros"), "x must be a 4-D"),
    "float16": (lambda: (*_args(dtype=torch.float16), 2, "zeros"), "dtype"),
    "bfloat16": (lambda: (*_args(dtype=torch.bfloat16), 2, "zeros"), "dtype"),
    "int64": (lambda: (torch.zeros(2, 3, 4, 5, dtype=torch.int64), torch.zeros(2, 36, 4, 5, dtype=torch.int64), 2,
                       "zeros"), "dtype"),
    "x float64, mask float32": (lambda: (_args(dtype=torch.float64)[0], _args()[1], 2, "zeros"), "dtype"),
    "x float32, mask float64": (lambda: (_args()[0], _args(dtype=torch.float64)[1], 2, "zeros"), "dtype"),
}
# the cases the registered op checks itself (shapes and dtypes; padding is a bool there)
OP_CASES = ["mask channels", "mask channels of another factor", "mask height", "mask width", "mask batch",
            "float16", "int64", "x float64, mask float32", "x float32, mask float64"]


class TestConvexUpsampleErrors:
    @pytest.mark.parametrize("forced_reference", [False, True])
    @pytest.mark.parametrize("name", list(BAD_CASES))
    def test_bad_arguments(self, name, forced_reference):
        make, message = BAD_CASES[name]
        with reference_mode(forced_reference):
            with pytest.raises(ValueError, match=message):
                convex_upsample(*make())

    @pytest.mark.parametrize("name", OP_CASES)
    def test_bad_arguments_of_the_registered_op(self, name):
        make, message = BAD_CASES[name]
        x, mask, factor, padding = make()
        with pytest.raises(ValueError, match=message):
            torch.ops.raft_msf.convex_upsample(x, mask, factor, padding == "replicate")

    @pytest.mark.parametrize("dtype", DTYPES)
    def test_bad_gradient_of_the_registered_backward_op(self, dtype):
        x, mask = _args(dtype=dtype)
        with pytest.raises(ValueError, match=r"grad must have shape \(2, 3, 8, 10\)"):
            torch.ops.raft_msf._convex_upsample_backward(torch.zeros(2, 3, 8, 9, dtype=dtype), x, mask, 2, False)
        other = torch.float32 if dtype == torch.float64 else torch.float64
        with pytest.raises(ValueError, match="grad and x must have the same dtype"):
            torch.ops.raft_msf._convex_upsample_backward(torch.zeros(2, 3, 8, 10, dtype=other), x, mask, 2, False)
        with pytest.raises(ValueError, match="mask must have shape"):
            torch.ops.raft_msf._convex_upsample_backward(torch.zeros(2, 3, 8, 10, dtype=dtype), x, mask[:, :9], 2, False)

    @pytest.mark.parametrize("name", ["x 3-D", "x 5-D", "factor 0", "factor -1", "mask 3-D"])
    def test_other_bad_arguments_of_the_registered_op_are_errors(self, name):
        x, mask, factor, _ = BAD_CASES[name][0]()
        with pytest.raises((ValueError, RuntimeError)):
            torch.ops.raft_msf.convex_upsample(x, mask, factor, False)


# ------------------------------------------------------------------------------------------------
# values
# ------------------------------------------------------------------------------------------------


class TestConvexUpsampleValues:
    @pytest.mark.parametrize("padding", PADDINGS)
    @pytest.mark.parametrize("dtype", DTYPES)
    @pytest.mark.parametrize("factor", FACTORS)
    @pytest.mark.parametrize("shape", SHAPES, ids=_ids)
    def test_against_reference(self, shape, factor, dtype, padding):
        x, mask = case(*shape, factor, dtype, seed=sum(shape) + factor)
        out = convex_upsample(x, mask, factor, padding)
        ref = reference.convex_upsample(x, mask, factor, padding)
        assert_convex_close(out, ref, x, "kernel vs reference")
        assert_convex_close(out, direct(x, mask, factor, padding), x, "kernel vs the formula")
        assert_convex_close(ref, direct(x, mask, factor, padding), x, "reference vs the formula")

    @pytest.mark.parametrize("padding", PADDINGS)
    @pytest.mark.parametrize("dtype", DTYPES)
    @pytest.mark.parametrize("shape", [(1, 4, 32, 104, 8), (2, 3, 31, 101, 3), (1, 5, 17, 43, 4)],
                             ids=_fids)
    def test_larger_maps(self, shape, dtype, padding):
        *size, factor = shape
        x, mask = case(*size, factor, dtype, seed=3, logit_scale=6.0)
        mask = mask.contiguous(memory_format=torch.channels_last)  # what a conv produces
        out = convex_upsample(x, mask, factor, padding)
        assert_convex_close(out, reference.convex_upsample(x, mask, factor, padding), x)

    def test_reference_mode_takes_the_reference(self):
        x, mask = case(2, 4, 5, 6, 3, seed=4)
        for padding in PADDINGS:
            with reference_mode(True):
                forced = convex_upsample(x, mask, 3, padding)
            assert torch.equal(forced, reference.convex_upsample(x, mask, 3, padding))
            assert_convex_close(convex_upsample(x, mask, 3, padding), forced, x)

    @pytest.mark.parametrize("factor", [21, 22])
    @pytest.mark.parametrize("channels_last", [False, True])
    def test_large_factor_either_side_of_the_transposed_mask_limit(self, factor, channels_last):
        # a contiguous mask's rows are transposed in cache up to 4096 logits per pixel (factor 21),
        # beyond that it is copied channels-last: both give the reference's values
        x, mask = case(1, 2, 2, 3, factor, seed=40)
        if channels_last:
            mask = mask.contiguous(memory_format=torch.channels_last)
        assert_convex_close(convex_upsample(x, mask, factor, "replicate"), reference.convex_upsample(x, mask, factor, "replicate"), x)

    @pytest.mark.parametrize("dtype", DTYPES)
    @pytest.mark.parametrize("kind", ["channels_last", "transposed", "permuted", "sliced"])
    def test_mask_layouts(self, kind, dtype):
        x, mask = case(3, 4, 6, 9, 2, dtype, seed=5)
        expected = convex_upsample(x, mask.contiguous(), 2, "replicate")
        nc = layout(mask, kind)
        assert not nc.is_contiguous()
        out = convex_upsample(x, nc, 2, "replicate")
        assert out.is_contiguous()
        assert_convex_close(out, expected, x)
        assert_convex_close(out, reference.convex_upsample(x, mask, 2, "replicate"), x)

    @pytest.mark.parametrize("dtype", DTYPES)
    @pytest.mark.parametrize("kind", ["channels_last", "transposed", "permuted", "sliced", "expanded"])
    def test_non_contiguous_x(self, kind, dtype):
        x, mask = case(3, 4, 6, 9, 2, dtype, seed=6)
        if kind == "expanded":  # stride 0 along the batch
            x = x[:1].expand(3, -1, -1, -1)
            nc = x
        else:
            nc = layout(x, kind)
        assert not nc.is_contiguous()
        for padding in PADDINGS:
            out = convex_upsample(nc, layout(mask, "channels_last"), 2, padding)
            assert out.is_contiguous()
            assert_convex_close(out, reference.convex_upsample(x.contiguous(), mask, 2, padding), x)

    @pytest.mark.parametrize("dtype", DTYPES)
    def test_broadcast_mask(self, dtype):
        # one logit vector for every pixel, as a stride-0 view (a mask head's bias alone)
        g = torch.Generator().manual_seed(7)
        x = torch.randn(2, 3, 5, 6, generator=g, dtype=dtype)
        mask = (2 * torch.randn(1, 9 * 16, 1, 1, generator=g, dtype=dtype)).expand(2, -1, 5, 6)
        for padding in PADDINGS:
            out = convex_upsample(x, mask, 4, padding)
            assert_convex_close(out, reference.convex_upsample(x, mask.contiguous(), 4, padding), x)
            assert_convex_close(out, direct(x, mask, 4, padding), x)

    @pytest.mark.parametrize("dtype", DTYPES)
    @pytest.mark.parametrize("padding", PADDINGS)
    def test_one_hot_masks_select_each_neighbour(self, padding, dtype):
        # neighbour k alone (others at -1e4: weight exp(-1e4) = 0): nearest upsampling of x shifted by (ky-1, kx-1)
        factor, (b, c, h, w) = 3, (2, 3, 4, 5)
        x = torch.randn(b, c, h, w, dtype=dtype)
        xp = F.pad(x, (1, 1, 1, 1), mode="replicate" if padding == "replicate" else "constant")
        for k in range(9):
            ky, kx = divmod(k, 3)
            mask = torch.full((b, 9, factor * factor, h, w), -1e4, dtype=dtype)
            mask[:, k] = 0.0
            out = convex_upsample(x, mask.view(b, -1, h, w), factor, padding)
            expected = xp[:, :, ky:ky + h, kx:kx + w].repeat_interleave(factor, 2).repeat_interleave(factor, 3)
            assert_convex_close(out, expected, x, f"neighbour {k}")

    @pytest.mark.parametrize("dtype", DTYPES)
    def test_channel_order_of_the_sub_pixels(self, dtype):
        # channel k f^2 + i f + j: sub-pixel (i, j) of every cell takes neighbour k(i, j), a different one per (i, j)
        factor, (b, c, h, w) = 3, (1, 2, 3, 4)
        x = torch.randn(b, c, h, w, dtype=dtype)
        mask = torch.full((b, 9, factor, factor, h, w), -1e4, dtype=dtype)
        choice = torch.tensor([[4, 0, 8], [5, 1, 3], [7, 2, 6]])  # k for (i, j)
        for i in range(factor):
            for j in range(factor):
                mask[:, choice[i, j], i, j] = 1.0
        out = convex_upsample(x, mask.view(b, -1, h, w), factor, "zeros")
        xp = F.pad(x, (1, 1, 1, 1))
        for i in range(factor):
            for j in range(factor):
                ky, kx = divmod(int(choice[i, j]), 3)
                assert_convex_close(out[:, :, i::factor, j::factor], xp[:, :, ky:ky + h, kx:kx + w], x, f"({i}, {j})")

    @pytest.mark.parametrize("dtype", DTYPES)
    def test_uniform_mask_is_a_3x3_box_filter(self, dtype):
        x = torch.randn(2, 3, 5, 7, dtype=dtype)
        mask = torch.zeros(2, 9 * 4, 5, 7, dtype=dtype)
        for padding, xp in (("zeros", F.pad(x, (1, 1, 1, 1))), ("replicate", F.pad(x, (1, 1, 1, 1), mode="replicate"))):
            box = F.avg_pool2d(xp, 3, stride=1).repeat_interleave(2, 2).repeat_interleave(2, 3)
            assert_convex_close(convex_upsample(x, mask, 2, padding), box, x, padding)

    @pytest.mark.parametrize("dtype", DTYPES)
    def test_constant_field_and_the_border(self, dtype):
        x = torch.full((1, 2, 4, 6), -1.5, dtype=dtype)
        x[:, 1] = 0.25
        _, mask = case(1, 2, 4, 6, 8, dtype, seed=8)
        replicate = convex_upsample(x, mask, 8, "replicate")
        assert_convex_close(replicate, x.repeat_interleave(8, 2).repeat_interleave(8, 3), x)
        zeros = convex_upsample(x, mask, 8, "zeros")
        assert_convex_close(zeros[..., 8:-8, 8:-8], replicate[..., 8:-8, 8:-8], x)  # interior cells
        assert (zeros[0, 0, 0, :] > -1.5 + 1e-3).all() and (zeros[0, 0, :, -1] > -1.5 + 1e-3).all()

    @pytest.mark.parametrize("dtype", DTYPES)
    @pytest.mark.parametrize("logit_scale", [80.0, 1e4])
    def test_large_logits(self, logit_scale, dtype):
        x, mask = case(2, 3, 6, 7, 4, dtype, seed=9, logit_scale=logit_scale)
        mask[0, :, 0, 0] = logit_scale  # every neighbour at the top: uniform weights
        mask[0, :, 0, 1] = -logit_scale  # every neighbour at the bottom: uniform weights
        for padding in PADDINGS:
            out = convex_upsample(x, mask, 4, padding)
            assert torch.isfinite(out).all()
            ref = reference.convex_upsample(x, mask, 4, padding)
            assert_convex_close(out, ref, x)
            assert_convex_close(out, direct(x, mask, 4, padding), x)

    @pytest.mark.parametrize("dtype", DTYPES)
    @pytest.mark.parametrize("padding", PADDINGS)
    def test_nan_logit_gives_nan_at_that_sub_pixel(self, padding, dtype):
        factor, (b, c, h, w) = 2, (2, 3, 4, 5)
        x, mask = case(b, c, h, w, factor, dtype, seed=10)
        spots = [(0, 4, 0, 1, 1, 2), (1, 0, 1, 0, 3, 4), (1, 8, 1, 1, 0, 0)]  # (b, k, i, j, y, x)
        for bb, k, i, j, y, xx in spots:
            mask[bb, k * factor * factor + i * factor + j, y, xx] = math.nan
        out = convex_upsample(x, mask, factor, padding)
        expected = torch.zeros(b, c, h * factor, w * factor, dtype=torch.bool)
        for bb, k, i, j, y, xx in spots:
            expected[bb, :, factor * y + i, factor * xx + j] = True
        assert torch.equal(out.isnan(), expected)
        assert_convex_close(out, reference.convex_upsample(x, mask, factor, padding), x)

    @pytest.mark.parametrize("dtype", DTYPES)
    @pytest.mark.parametrize("padding", PADDINGS)
    @pytest.mark.parametrize("where", [(0, 0), (0, 3), (2, 2), (3, 4)], ids=lambda p: f"y{p[0]}x{p[1]}")
    def test_nan_in_x_propagates_to_every_output_that_uses_it(self, where, padding, dtype):
        factor, (b, c, h, w) = 3, (2, 3, 4, 5)
        x, mask = case(b, c, h, w, factor, dtype, seed=11)
        y0, x0 = where
        x[1, 2, y0, x0] = math.nan
        out = convex_upsample(x, mask, factor, padding)
        cells = torch.zeros(b, c, h, w, dtype=torch.bool)
        cells[1, 2, max(y0 - 1, 0):y0 + 2, max(x0 - 1, 0):x0 + 2] = True  # cells whose 3x3 neighbourhood holds it
        expected = cells.repeat_interleave(factor, 2).repeat_interleave(factor, 3)
        assert torch.equal(out.isnan(), expected)
        assert_convex_close(out, reference.convex_upsample(x, mask, factor, padding), x)

    @pytest.mark.parametrize("dtype", DTYPES)
    def test_inf_in_x_matches_the_reference(self, dtype):
        x, mask = case(1, 2, 4, 5, 2, dtype, seed=12)
        x[0, 0, 1, 1], x[0, 0, 1, 2], x[0, 1, 3, 4] = math.inf, -math.inf, math.inf  # +inf - inf = NaN where both mix
        for padding in PADDINGS:
            out = convex_upsample(x, mask, 2, padding)
            ref = reference.convex_upsample(x, mask, 2, padding)
            assert ref.isnan().any() and ref.isinf().any()
            assert torch.equal(out.isnan(), ref.isnan()) and torch.equal(out.isinf(), ref.isinf())
            assert torch.equal(out[out.isinf()], ref[ref.isinf()])
            assert_convex_close(out, ref, x)

    @pytest.mark.parametrize("dtype", DTYPES)
    @pytest.mark.parametrize("logit", [-math.inf, -1e30, -1e4])
    def test_inf_in_x_with_a_zero_weight_gives_nan_like_the_reference(self, logit, dtype):
        # the softmax weight of neighbour 0 is exactly 0 (exp underflows in both dtypes, as in torch.softmax):
        # 0 * inf = NaN at those sub-pixels, as the reference
        x, mask = case(1, 2, 4, 5, 2, dtype, seed=12)
        x[0, 0, 1, 1] = math.inf  # neighbour 0 of cell (2, 2)
        mask[0, 0:4, 2, 2] = logit  # neighbour 0, every sub-pixel of cell (2, 2)
        for padding in PADDINGS:
            out = convex_upsample(x, mask, 2, padding)
            ref = reference.convex_upsample(x, mask, 2, padding)
            assert ref[0, 0, 4:6, 4:6].isnan().all() and ref[0, 0, :4, :4].isinf().all()
            assert torch.equal(out.isnan(), ref.isnan()), f"NaN where the reference has none or the reverse ({padding})"
            assert torch.equal(out.isinf(), ref.isinf())
            assert_convex_close(out, ref, x)

    def test_tolerance_accepts_rounding_and_rejects_wrong_weights(self):
        """The float32 tolerance: rounding-level differences pass, any wrong weight fails."""
        factor, (b, c, h, w) = 4, (2, 3, 5, 6)
        x, mask = case(b, c, h, w, factor, torch.float32, seed=13, logit_scale=80.0)
        ref = reference.convex_upsample(x, mask, factor, "zeros")
        xp = F.pad(x, (1, 1, 1, 1))

        def mix(weights, xp):  # weights (B, 3, 3, f, f, h, w)
            out = x.new_zeros(b, c, h, factor, w, factor)
            for ky in range(3):
                for kx in range(3):
                    out += weights[:, ky, kx].permute(0, 3, 1, 4, 2)[:, None] * \
                        xp[:, :, ky:ky + h, kx:kx + w][:, :, :, None, :, None]
            return out.reshape(b, c, h * factor, w * factor)

        logits = mask.view(b, 3, 3, factor, factor, h, w)
        e = logits.exp()  # no max subtraction: fine up to logits ~88 in float32
        plain = e / e.sum((1, 2), keepdim=True)
        assert_convex_close(mix(plain, xp), ref, x)
        g = torch.Generator().manual_seed(0)
        noisy = e * (1 + 20 * 2.0**-24 * (2 * torch.rand(e.shape, generator=g) - 1))  # an exp with 20-ulp errors
        assert_convex_close(mix(noisy / noisy.sum((1, 2), keepdim=True), xp), ref, x)
        wrong = {
            "(i, j) swapped": plain.transpose(3, 4),
            "3x3 transposed": plain.transpose(1, 2),
            "one weight 1e-4 off": (lambda t: t / t.sum((1, 2), keepdim=True))(
                e * torch.tensor([1, 1, 1, 1, 1 + 1e-4, 1, 1, 1, 1]).view(1, 3, 3, 1, 1, 1, 1)),
        }
        for name, weights in wrong.items():
            with pytest.raises(AssertionError):
                assert_convex_close(mix(weights, xp), ref, x, name)
        with pytest.raises(AssertionError):  # the other padding
            assert_convex_close(mix(plain, F.pad(x, (1, 1, 1, 1), mode="replicate")), ref, x)


# ------------------------------------------------------------------------------------------------
# every ISA copy of the float32 kernel
# ------------------------------------------------------------------------------------------------


# (B, C, h, w, factor): vector tails (w and C not multiples of the lanes), a 1x1 map, factor 8
ISA_CASES = [(1, 1, 1, 1, 8), (2, 4, 1, 7, 2), (3, 5, 2, 3, 3), (1, 4, 9, 13, 4), (1, 3, 32, 104, 8),
             (2, 5, 7, 19, 1), (1, 17, 5, 6, 2)]


class TestConvexUpsampleISA:
    @pytest.mark.parametrize("case_", ISA_CASES, ids=_fids)
    def test_matches_reference(self, isa, case_):
        *shape, factor = case_
        x, mask = case(*shape, factor, seed=sum(case_))
        for padding in PADDINGS:
            for kind in ("contiguous", "channels_last", "transposed"):
                out = convex_upsample(x, layout(mask, kind), factor, padding)
                assert out.is_contiguous()
                assert_convex_close(out, reference.convex_upsample(x, mask, factor, padding), x, f"{padding} {kind}")

    @pytest.mark.parametrize("logit_scale", [80.0, 1e4])
    def test_large_logits(self, isa, logit_scale):
        x, mask = case(2, 5, 6, 11, 8, seed=14, logit_scale=logit_scale)
        mask[1, :, 2, 3] = logit_scale
        mask[1, :, 3, 3] = -logit_scale
        mask = mask.contiguous(memory_format=torch.channels_last)
        for padding in PADDINGS:
            out = convex_upsample(x, mask, 8, padding)
            assert torch.isfinite(out).all()
            assert_convex_close(out, reference.convex_upsample(x, mask, 8, padding), x)

    def test_non_finite(self, isa):
        x, mask = case(2, 5, 6, 11, 4, seed=15)
        x[0, 1, 2, 3], x[1, 4, 0, 10] = math.nan, math.inf
        mask[0, 17, 4, 5], mask[1, 3, 5, 0], mask[1, 100, 0, 0] = math.nan, -math.inf, math.inf
        mask = mask.contiguous(memory_format=torch.channels_last)
        for padding in PADDINGS:
            out = convex_upsample(x, mask, 4, padding)
            ref = reference.convex_upsample(x, mask, 4, padding)
            assert torch.equal(out.isnan(), ref.isnan()) and torch.equal(out.isinf(), ref.isinf())
            assert_convex_close(out, ref, x)

    def test_float64_ignores_the_isa(self, isa):
        x, mask = case(2, 3, 5, 9, 3, torch.float64, seed=16)
        for padding in PADDINGS:
            assert_convex_close(convex_upsample(x, mask, 3, padding), reference.convex_upsample(x, mask, 3, padding), x)

    @pytest.mark.parametrize("case_", ISA_CASES, ids=_fids)
    def test_gradients(self, isa, case_):
        # the float32 backward's per-pixel pass runs in this ISA's copy: vector tails of the
        # f^2 sub-pixels (f = 1, 2, 3), of C and of the row chunk; both mask layouts it reads
        *shape, factor = case_
        x, mask = case(*shape, factor, seed=17 + sum(case_))
        for padding in PADDINGS:
            _, want = grads(reference.convex_upsample, x, mask, factor, padding)
            for kind in ("contiguous", "channels_last", "transposed"):
                _, got = grads(convex_upsample, x, layout(mask, kind), factor, padding)
                for a, e, name in zip(got, want, ("x", "mask")):
                    assert a.is_contiguous()
                    assert_grad_close(a, e, f"{isa} {padding} {kind} grad {name}")

    @pytest.mark.parametrize("factor", [21, 22])
    def test_gradients_either_side_of_the_transposed_limit(self, isa, factor):
        # up to 4096 logits per pixel (factor 21) the logit gradients go through the chunk
        # buffer, beyond that straight to the output
        x, mask = case(1, 2, 2, 3, factor, seed=41)
        _, want = grads(reference.convex_upsample, x, mask, factor, "replicate")
        for kind in ("contiguous", "channels_last"):
            _, got = grads(convex_upsample, x, layout(mask, kind), factor, "replicate")
            for a, e, name in zip(got, want, ("x", "mask")):
                assert_grad_close(a, e, f"{isa} {kind} grad {name}")

    @pytest.mark.parametrize("logit_scale", [80.0, 1e4])
    def test_large_logit_gradients(self, isa, logit_scale):
        x, mask = case(2, 5, 6, 11, 8, seed=42, logit_scale=logit_scale)
        mask[1, :, 2, 3] = logit_scale
        for padding in PADDINGS:
            _, got = grads(convex_upsample, x, mask, 8, padding)
            _, want = grads(reference.convex_upsample, x, mask, 8, padding)
            for a, e, name in zip(got, want, ("x", "mask")):
                assert torch.isfinite(a).all()
                assert_grad_close(a, e, f"{isa} {padding} grad {name}")

    def test_non_finite_gradients(self, isa):
        x, mask = case(2, 5, 6, 11, 4, seed=43)
        x[0, 1, 2, 3] = math.nan
        mask[0, 17, 4, 5], mask[1, 3, 5, 0] = math.nan, -math.inf
        for padding in PADDINGS:
            _, got = grads(convex_upsample, x, mask, 4, padding)
            _, want = grads(reference.convex_upsample, x, mask, 4, padding)
            for a, e, name in zip(got, want, ("x", "mask")):
                assert torch.equal(a.isnan(), e.isnan()), f"{isa} {padding} grad {name}"
                assert_grad_close(a, e, f"{isa} {padding} grad {name}")

    @pytest.mark.parametrize("shape", [(1, 4, 32, 40, 8), (3, 5, 9, 21, 3)], ids=_fids)
    def test_thread_count_independent(self, isa, num_threads, shape):
        *size, factor = shape
        x, mask = case(*size, factor, seed=18)
        mask = mask.contiguous(memory_format=torch.channels_last)
        for padding in PADDINGS:
            torch.set_num_threads(2)
            two = convex_upsample(x, mask, factor, padding)
            again = convex_upsample(x, mask, factor, padding)
            torch.set_num_threads(1)
            one = convex_upsample(x, mask, factor, padding)
            torch.set_num_threads(num_threads)
            assert torch.equal(two, again) and torch.equal(two, one), padding

    @pytest.mark.parametrize("shape", [(1, 4, 32, 40, 8), (3, 5, 9, 21, 3)], ids=_fids)
    def test_gradients_thread_count_independent(self, isa, num_threads, shape):
        *size, factor = shape
        x, mask = case(*size, factor, seed=44)
        for padding in PADDINGS:
            runs = []
            for threads in (2, 1, 3):
                torch.set_num_threads(threads)
                runs.append(grads(convex_upsample, x, mask, factor, padding)[1])
            torch.set_num_threads(num_threads)
            for run in runs[1:]:
                for a, e in zip(run, runs[0]):
                    assert torch.equal(a, e), padding


@pytest.mark.parametrize("dtype", DTYPES)
def test_thread_count_independent_on_the_default_isa(dtype, num_threads):
    x, mask = case(2, 3, 24, 29, 8, dtype, seed=19)
    outs = []
    for threads in (2, 1, 2):
        torch.set_num_threads(threads)
        outs.append(convex_upsample(x, mask, 8, "replicate"))
    assert torch.equal(outs[0], outs[1]) and torch.equal(outs[0], outs[2])


# ------------------------------------------------------------------------------------------------
# gradients
# ------------------------------------------------------------------------------------------------


class TestConvexUpsampleGradients:
    @pytest.mark.parametrize("padding", PADDINGS)
    @pytest.mark.parametrize("factor", [2, 3])
    def test_gradcheck(self, factor, padding):
        x, mask = case(1, 2, 2, 3, factor, torch.float64, seed=20)
        inputs = (x.requires_grad_(), mask.requires_grad_())
        assert gradcheck64(lambda a, m: convex_upsample(a, m, factor, padding), inputs)

    @pytest.mark.parametrize("padding", PADDINGS)
    def test_gradcheck_edge_maps(self, padding):
        for h, w in ((1, 1), (1, 3)):
            x, mask = case(1, 2, h, w, 2, torch.float64, seed=21)
            inputs = (x.requires_grad_(), mask.requires_grad_())
            assert gradcheck64(lambda a, m: convex_upsample(a, m, 2, padding), inputs)

    @pytest.mark.parametrize("padding", PADDINGS)
    def test_double_backward_raises(self, padding):
        x, mask = case(1, 2, 2, 2, 2, torch.float64, seed=22)
        a, m = x.requires_grad_(), mask.requires_grad_()
        ga, gm = torch.autograd.grad(convex_upsample(a, m, 2, padding), (a, m), torch.ones(1, 2, 4, 4, dtype=torch.float64),
                                     create_graph=True)
        with pytest.raises(RuntimeError, match="not differentiable: double backward of convex_upsample"):
            torch.autograd.grad(ga.sum() + gm.sum(), (a, m))

    @pytest.mark.parametrize("padding", PADDINGS)
    def test_reference_path_supports_double_backward(self, padding):
        x, mask = case(1, 2, 2, 2, 2, torch.float64, seed=22)
        inputs = (x.requires_grad_(), mask.requires_grad_())
        assert torch.autograd.gradgradcheck(lambda a, m: reference.convex_upsample(a, m, 2, padding), inputs)

    @pytest.mark.parametrize("padding", PADDINGS)
    @pytest.mark.parametrize("dtype", DTYPES)
    @pytest.mark.parametrize("factor", [1, 3, 8])
    def test_against_reference(self, factor, dtype, padding):
        x, mask = case(3, 5, 4, 6, factor, dtype, seed=23)
        out, got = grads(convex_upsample, x, mask, factor, padding)
        ref, want = grads(reference.convex_upsample, x, mask, factor, padding)
        assert_convex_close(out, ref, x)
        for a, e, name in zip(got, want, ("x", "mask")):
            assert a.shape == e.shape and torch.isfinite(a).all()
            assert_grad_close(a, e, f"grad {name}")

    @pytest.mark.parametrize("which", [(True, False), (False, True)], ids=["x_only", "mask_only"])
    @pytest.mark.parametrize("dtype", DTYPES)
    def test_gradient_of_one_input(self, which, dtype):
        x, mask = case(2, 3, 4, 5, 2, dtype, seed=24)
        for padding in PADDINGS:
            (_, got), (_, want) = (grads(fn, x, mask, 2, padding, which=which)
                                   for fn in (convex_upsample, reference.convex_upsample))
            assert len(got) == len(want) == 1
            assert_grad_close(got[0], want[0])

    @pytest.mark.parametrize("dtype", DTYPES)
    def test_non_contiguous_inputs_and_upstream_gradient(self, dtype):
        x, mask = case(2, 3, 5, 6, 2, dtype, seed=25)
        nx, nm = layout(x, "transposed"), layout(mask, "channels_last")
        g = torch.randn(2, 3, 12, 10, dtype=dtype).transpose(-1, -2)  # non-contiguous upstream gradient
        results = []
        for fn, (a, m) in ((convex_upsample, (nx, nm)), (reference.convex_upsample, (x, mask))):
            a, m = a.detach().requires_grad_(), m.detach().requires_grad_()
            results.append(torch.autograd.grad(fn(a, m, 2, "replicate"), (a, m), g))
        for a, e in zip(*results):
            assert_grad_close(a, e)

    def test_large_logit_gradients_are_finite(self):
        x, mask = case(1, 3, 4, 5, 4, torch.float32, seed=27, logit_scale=1e4)
        _, got = grads(convex_upsample, x, mask, 4, "zeros")
        _, want = grads(reference.convex_upsample, x, mask, 4, "zeros")
        for a, e in zip(got, want):
            assert torch.isfinite(a).all()
            assert_grad_close(a, e)

    @pytest.mark.parametrize("padding", PADDINGS)
    @pytest.mark.parametrize("dtype", DTYPES)
    def test_gradients_have_the_same_bits_on_1_2_and_3_threads(self, dtype, padding, num_threads):
        x, mask = case(2, 4, 12, 17, 8, dtype, seed=28)
        runs = []
        for threads in (1, 2, 3):
            torch.set_num_threads(threads)
            runs.append(grads(convex_upsample, x, mask, 8, padding)[1])
        for run in runs[1:]:
            for a, e in zip(run, runs[0]):
                assert torch.equal(a, e)

    def test_torch_compile_aot_eager(self):
        x, mask = case(2, 3, 4, 5, 2, torch.float32, seed=29)
        compiled = torch.compile(lambda a, m, f, p: 2.0 * convex_upsample(a, m, f, p), backend="aot_eager",
                                 fullgraph=True)
        out, got = grads(compiled, x, mask, 2, "replicate")
        ref, want = grads(lambda a, m, f, p: 2.0 * reference.convex_upsample(a, m, f, p), x, mask, 2, "replicate")
        assert_convex_close(out, ref, 2 * x)
        for a, e in zip(got, want):
            assert_grad_close(a, e)


# ------------------------------------------------------------------------------------------------
# opcheck
# ------------------------------------------------------------------------------------------------


# (dtype, requires_grad, replicate, factor, channels-last mask)
OPCHECK_CASES = [(torch.float32, False, False, 2, False), (torch.float32, True, True, 3, True),
                 (torch.float64, True, False, 2, False), (torch.float64, False, True, 1, True)]


@pytest.mark.parametrize("dtype, requires_grad, replicate, factor, channels_last", OPCHECK_CASES,
                         ids=lambda v: str(v).replace("torch.", ""))
def test_opcheck(dtype, requires_grad, replicate, factor, channels_last):
    x, mask = case(2, 3, 3, 4, factor, dtype, seed=30)
    if channels_last:
        mask = mask.contiguous(memory_format=torch.channels_last)
    args = (x.requires_grad_(requires_grad), mask.requires_grad_(requires_grad), factor, replicate)
    torch.library.opcheck(torch.ops.raft_msf.convex_upsample.default, args)


@pytest.mark.parametrize("dtype, requires_grad, replicate, factor, channels_last", OPCHECK_CASES,
                         ids=lambda v: str(v).replace("torch.", ""))
def test_opcheck_backward_op(dtype, requires_grad, replicate, factor, channels_last):
    x, mask = case(2, 3, 3, 4, factor, dtype, seed=31)
    if channels_last:
        mask = mask.contiguous(memory_format=torch.channels_last)
    grad = torch.randn(2, 3, 3 * factor, 4 * factor, generator=torch.Generator().manual_seed(32), dtype=dtype)
    torch.library.opcheck(torch.ops.raft_msf._convex_upsample_backward.default, (grad, x, mask, factor, replicate))
