"""1-D (stereo) correlation: corr1d_* ops, CorrBlock1D and AlternateCorrBlock1D against RAFT-Stereo.

The independent oracle is RAFT-Stereo's own formulation (princeton-vl/RAFT-Stereo core/corr.py
CorrBlock1D + core/utils/utils.py bilinear_sampler), written out below: einsum volume divided
by sqrt(D), avg_pool2d([1, 2]) levels, grid_sample(align_corners=True) on the (N, 1, 1, w)
level at y = 0, `.float()` output. Where it gives NaN (width-1 levels, NaN/Inf centres) the
oracle is raft_msf.ops.reference.
"""

import pytest
import torch
import torch.nn.functional as F
from hypothesis import given, settings
from hypothesis import strategies as st

from raft_msf.ops import (
    AlternateCorrBlock1D,
    CorrBlock1D,
    corr1d_lookup,
    corr1d_lookup_alt,
    corr1d_pyramid,
    reference,
    reference_mode,
)
from tests._testing import assert_close, gradcheck64, pixel_grid


def _raft_stereo_pyramid(fmap1, fmap2, num_levels):
    b, d, h, w1 = fmap1.shape
    w2 = fmap2.shape[-1]
    corr = torch.einsum("aijk,aijh->ajkh", fmap1, fmap2).reshape(b, h, w1, 1, w2)
    corr = corr / torch.sqrt(torch.tensor(d).float())
    corr = corr.reshape(b * h * w1, 1, 1, w2)
    pyramid = [corr]
    for _ in range(num_levels - 1):  # RAFT-Stereo builds one more level that it never reads
        corr = F.avg_pool2d(corr, [1, 2], stride=[1, 2])
        pyramid.append(corr)
    return pyramid


def _raft_stereo_lookup(pyramid, coords, radius):
    r = radius
    coords = coords[:, :1].permute(0, 2, 3, 1)
    batch, h1, w1, _ = coords.shape
    dx = torch.linspace(-r, r, 2 * r + 1, dtype=coords.dtype).view(2 * r + 1, 1)
    out = []
    for i, corr in enumerate(pyramid):
        x0 = dx + coords.reshape(batch * h1 * w1, 1, 1, 1) / 2**i
        y0 = torch.zeros_like(x0)
        w = corr.shape[-1]
        grid = torch.cat([2 * x0 / (w - 1) - 1, y0], dim=-1)  # H = 1: y is not normalised
        out.append(F.grid_sample(corr, grid, align_corners=True).view(batch, h1, w1, -1))
    return torch.cat(out, dim=-1).permute(0, 3, 1, 2).contiguous().float()


def _raft_stereo(fmap1, fmap2, coords_list, num_levels, radius):
    pyramid = _raft_stereo_pyramid(fmap1, fmap2, num_levels)
    return [_raft_stereo_lookup(pyramid, c, radius) for c in coords_list]


def _inputs(b=2, c=6, h=3, w1=13, w2=27, dtype=torch.float32, spread=3.0, requires_grad=False):
    f1 = torch.randn(b, c, h, w1, dtype=dtype, requires_grad=requires_grad)
    f2 = torch.randn(b, c, h, w2, dtype=dtype, requires_grad=requires_grad)
    coords = pixel_grid(b, h, w1, dtype)
    coords[:, 0] = coords[:, 0] * (w2 / w1) + spread * torch.randn(b, h, w1, dtype=dtype) + 0.123
    return f1, f2, coords


def _grads(outs, inputs, weights):
    return torch.autograd.grad(outs, inputs, weights, allow_unused=True)


BLOCKS = {
    "fused": lambda *a: CorrBlock1D(*a),
    "dense": lambda *a: CorrBlock1D(*a, fused_backward=False),
    "alt": lambda *a: AlternateCorrBlock1D(*a),
}


class TestAgainstRaftStereo:
    @pytest.mark.parametrize("kind", list(BLOCKS))
    @pytest.mark.parametrize("levels,radius", [(4, 4), (3, 2), (1, 0)])
    def test_values_and_grads(self, kind, levels, radius):
        f1, f2, coords = _inputs(requires_grad=True)
        coords_list = [coords.clone().requires_grad_(), (coords + 1.7).requires_grad_()]
        block = BLOCKS[kind](f1, f2, levels, radius)
        assert block.out_channels == levels * (2 * radius + 1)
        outs = [block(c) for c in coords_list]
        refs = _raft_stereo(f1, f2, coords_list, levels, radius)
        weights = [torch.randn_like(o) for o in outs]
        for o, r in zip(outs, refs):
            assert o.shape == (2, levels * (2 * radius + 1), 3, 13) and o.dtype == torch.float32
            assert_close(o, r)
        got = _grads(outs, (f1, f2, *coords_list), weights)
        want = _grads(refs, (f1, f2, *coords_list), weights)
        for a, b in zip(got, want):
            assert_close(a, b, scale=10)
        for g in got[2:]:
            assert (g[:, 1] == 0).all()  # y is not read: zero gradient, as in RAFT-Stereo's grid

    def test_channel_order_worked_example(self):
        torch.manual_seed(1)
        f1, f2, coords = _inputs(b=1, h=2, w1=9, w2=40, spread=0.0)
        block = CorrBlock1D(f1, f2, 4, 4)
        coords[0, 0, 1, 5] = 21.3
        out = block(coords)
        level0 = torch.einsum("c,cj->j", f1[0, :, 1, 5], f2[0, :, 1]) / 6**0.5
        for level, offset in [(0, -4), (0, 3), (1, 0), (2, 2), (3, -1)]:
            row = level0
            for _ in range(level):
                row = 0.5 * (row[0 : 2 * (row.numel() // 2) : 2] + row[1 : 2 * (row.numel() // 2) : 2])
            x = 21.3 / 2**level + offset
            x0 = int(x // 1)
            fx = x - x0
            value = (1 - fx) * row[x0] + fx * row[x0 + 1]
            assert_close(out[0, level * 9 + offset + 4, 1, 5], value.float())  # channel l*K + a

    def test_width_one_level_finite(self):
        # W2 = 8, L = 4: the last level has width 1; RAFT-Stereo divides by w - 1 = 0 there.
        f1, f2, coords = _inputs(b=1, w1=5, w2=8, spread=1.0, requires_grad=True)
        raft = _raft_stereo(f1, f2, [coords], 4, 2)[0]
        assert torch.isnan(raft[:, 15:]).any()
        for kind in BLOCKS:
            out = BLOCKS[kind](f1, f2, 4, 2)(coords)
            assert torch.isfinite(out).all()
            with reference_mode():
                ref = CorrBlock1D(f1, f2, 4, 2)(coords)
            assert_close(out, ref)
            assert_close(out[:, :15], raft[:, :15])  # the other levels agree with RAFT-Stereo
            g = torch.autograd.grad(out.sum(), (f1, f2))
            gr = torch.autograd.grad(ref.sum(), (f1, f2))
            for a, b in zip(g, gr):
                assert torch.isfinite(a).all()
                assert_close(a, b, scale=10)

    @pytest.mark.parametrize("kind", list(BLOCKS))
    def test_nan_inf_far_coords(self, kind):
        f1, f2, coords = _inputs(requires_grad=True)
        coords[0, 0, 0, 0] = float("nan")
        coords[0, 0, 1, 1] = float("inf")
        coords[1, 0, 2, 2] = -float("inf")
        coords[1, 0, 0, 3] = 1e30
        coords[0, 0, 2, 4] = -1e9
        coords[1, 0, 1, 5] = 27.6  # partly outside
        coords[0, 1] = float("nan")  # y is never read
        coords.requires_grad_()
        out = BLOCKS[kind](f1, f2, 3, 2)(coords)
        with reference_mode():
            ref = CorrBlock1D(f1, f2, 3, 2)(coords)
        assert torch.isfinite(out).all()
        assert_close(out, ref)
        for b, h, w in [(0, 0, 0), (0, 1, 1), (1, 2, 2), (1, 0, 3), (0, 2, 4)]:
            assert (out[b, :, h, w] == 0).all()
        weights = torch.randn_like(out)
        g = torch.autograd.grad((out * weights).sum(), (f1, f2, coords))
        gr = torch.autograd.grad((ref * weights).sum(), (f1, f2, coords))
        for a, b in zip(g, gr):
            assert torch.isfinite(a).all()
            assert_close(a, b, scale=10)

    def test_float64_inputs_give_float_output(self):
        f1, f2, coords = _inputs(dtype=torch.float64, requires_grad=True)
        for kind in BLOCKS:
            out = BLOCKS[kind](f1, f2, 3, 3)(coords)
            assert out.dtype == torch.float32  # RAFT-Stereo's .float()
            ref = reference.corr1d_lookup(reference.corr1d_pyramid(f1, f2, 3), coords, 3)
            torch.testing.assert_close(out, ref.float(), rtol=1e-6, atol=1e-6)
            g = torch.autograd.grad(out.sum(), (f1, f2))
            gr = torch.autograd.grad(ref.float().sum(), (f1, f2))
            for a, b in zip(g, gr):
                assert a.dtype == torch.float64
                torch.testing.assert_close(a, b, rtol=1e-9, atol=1e-9)

    def test_half_maps_and_one_channel_coords(self):
        f1, f2, coords = _inputs()
        ref = CorrBlock1D(f1.half().float(), f2.half().float(), 2, 1)(coords)
        out = CorrBlock1D(f1.half(), f2.half(), 2, 1)(coords[:, :1].double())
        assert out.dtype == torch.float32
        assert_close(out, ref)
        alt = AlternateCorrBlock1D(f1.bfloat16(), f2.bfloat16(), 2, 1)(coords)
        assert alt.dtype == torch.float32

    def test_pyramid_views_like_raft_stereo(self):
        f1, f2, _ = _inputs()
        block = CorrBlock1D(f1, f2, 4, 4)
        raft = _raft_stereo_pyramid(f1, f2, 4)
        for ours, theirs in zip(block.corr_pyramid, raft):
            assert ours.shape == theirs.shape
            assert_close(ours, theirs)


class TestOps:
    @pytest.mark.parametrize("permuted", [False, True])
    def test_pyramid_and_lookup_match_reference(self, dtype, permuted):
        f1, f2, coords = _inputs(dtype=dtype)
        if permuted:
            f1 = f1.permute(0, 1, 3, 2).contiguous().permute(0, 1, 3, 2)
            f2 = f2.permute(0, 2, 3, 1).contiguous().permute(0, 3, 1, 2)
            coords = coords.permute(0, 1, 3, 2).contiguous().permute(0, 1, 3, 2)
        f1.requires_grad_()
        f2.requires_grad_()
        coords.requires_grad_()
        pyr = corr1d_pyramid(f1, f2, 4)
        rpyr = reference.corr1d_pyramid(f1, f2, 4)
        assert [tuple(p.shape) for p in pyr] == [(78, 27), (78, 13), (78, 6), (78, 3)]
        for a, b in zip(pyr, rpyr):
            assert a.dtype == dtype
            assert_close(a, b)
        out = corr1d_lookup(pyr, coords, 3)
        ref = reference.corr1d_lookup(rpyr, coords, 3)
        assert out.dtype == dtype
        assert_close(out, ref)
        alt = corr1d_lookup_alt(f1, f2, coords, 4, 3)
        assert_close(alt, ref)
        w = torch.randn_like(out)
        gr = torch.autograd.grad(ref, (f1, f2, coords), w)
        for got in (out, alt):
            ga = torch.autograd.grad(got, (f1, f2, coords), w)
            for a, b in zip(ga, gr):
                assert_close(a, b, scale=10)

    def test_lookup_level_grads(self, dtype):
        f1, f2, coords = _inputs(dtype=dtype)
        pyr = [p.requires_grad_() for p in reference.corr1d_pyramid(f1, f2, 3)]
        out = corr1d_lookup(pyr, coords, 2)
        ref = reference.corr1d_lookup(pyr, coords, 2)
        w = torch.randn_like(out)
        for a, b in zip(torch.autograd.grad(out, pyr, w), torch.autograd.grad(ref, pyr, w)):
            assert_close(a, b, scale=10)

    @pytest.mark.parametrize("need", [(True, False, False), (False, True, False), (False, False, True)])
    def test_partial_grads(self, need):
        f1, f2, coords = _inputs(dtype=torch.float64)
        inputs = [t.requires_grad_(n) for t, n in zip((f1, f2, coords), need)]
        wanted = [t for t, n in zip(inputs, need) if n]
        for fn in (
            lambda: corr1d_lookup(corr1d_pyramid(f1, f2, 2), coords, 1),
            lambda: corr1d_lookup_alt(f1, f2, coords, 2, 1),
            lambda: CorrBlock1D(f1, f2, 2, 1)(coords).double(),
        ):
            (g,) = torch.autograd.grad(fn().square().sum(), wanted)
            (gr,) = torch.autograd.grad(reference.corr1d_lookup_alt(f1, f2, coords, 2, 1).square().sum(), wanted)
            torch.testing.assert_close(g, gr, rtol=1e-5, atol=1e-6)

    def test_empty(self):
        f1, f2, coords = _inputs(b=0, requires_grad=True)
        for block in (CorrBlock1D(f1, f2, 2, 1), CorrBlock1D(f1, f2, 2, 1, fused_backward=False),
                      AlternateCorrBlock1D(f1, f2, 2, 1)):
            out = block(coords)
            assert out.shape == (0, 6, 3, 13)
            out.sum().backward()
            assert f1.grad.shape == f1.shape and f2.grad.shape == f2.shape
        f1, f2, coords = _inputs(c=0, requires_grad=True)
        out = CorrBlock1D(f1, f2, 2, 1, scale=1.0)(coords)
        assert (out == 0).all()

    @pytest.mark.grad
    @pytest.mark.parametrize("seed", [0, 1])
    def test_gradcheck(self, seed):
        torch.manual_seed(seed)
        f1, f2, coords = _inputs(b=2, c=3, h=2, w1=3, w2=7, dtype=torch.float64, spread=1.5, requires_grad=True)
        coords.requires_grad_()
        fast = {"fast_mode": True}
        assert gradcheck64(lambda a, b, c: corr1d_lookup(corr1d_pyramid(a, b, 3, 0.7), c, 1), (f1, f2, coords), **fast)
        assert gradcheck64(lambda a, b, c: corr1d_lookup_alt(a, b, c, 3, 1, 0.7), (f1, f2, coords), **fast)
        pyr = [p.detach().requires_grad_() for p in reference.corr1d_pyramid(f1, f2, 2)]
        assert gradcheck64(lambda c, p, q: corr1d_lookup([p, q], c, 2), (coords, *pyr), **fast)

    @pytest.mark.grad
    def test_block_backward_matches_autograd_float64(self):
        # The deferred block backward against the reference's autograd, in float64.
        torch.manual_seed(3)
        f1, f2, _ = _inputs(b=2, c=4, h=2, w1=5, w2=11, dtype=torch.float64, requires_grad=True)
        coords = [_inputs(b=2, h=2, w1=5, w2=11, dtype=torch.float64, spread=4.0 * (t + 1))[2] for t in range(3)]
        weights = [torch.randn(2, 3 * 5, 2, 5, dtype=torch.float64) for _ in coords]
        g = torch.ops.raft_msf._corr1d_block_backward(weights, coords, f1.detach(), f2.detach(), 3, 2, 0.3, True, True)
        pyr = reference.corr1d_pyramid(f1, f2, 3, 0.3)
        outs = [reference.corr1d_lookup(pyr, c, 2) for c in coords]
        gr = torch.autograd.grad(outs, (f1, f2), weights)
        for a, b in zip(g, gr):
            assert_close(a, b)

    @pytest.mark.parametrize("requires_grad", [False, True])
    def test_opcheck(self, requires_grad):
        f1, f2, coords = _inputs(b=2, c=3, h=2, w1=4, w2=9, requires_grad=requires_grad)
        coords.requires_grad_(requires_grad)
        torch.library.opcheck(torch.ops.raft_msf.corr1d_pyramid, (f1, f2, 3, 0.5))
        torch.library.opcheck(torch.ops.raft_msf.corr1d_lookup_alt, (f1, f2, coords, 3, 1, 0.5))
        pyr = [p.detach().requires_grad_(requires_grad) for p in reference.corr1d_pyramid(f1, f2, 3)]
        torch.library.opcheck(torch.ops.raft_msf.corr1d_lookup, (pyr, coords, 1))
        torch.library.opcheck(torch.ops.raft_msf.corr1d_lookup, (pyr, coords[:, :1].contiguous(), 2))

    def test_backward_ops_fake(self):
        f1, f2, coords = _inputs(b=2, c=3, h=2, w1=4, w2=9)
        grads = [torch.randn(2, 9, 2, 4) for _ in range(2)]
        torch.library.opcheck(
            torch.ops.raft_msf._corr1d_block_backward,
            (grads, [coords, coords[:, :1] + 1], f1, f2, 3, 1, 0.25, True, True),
            test_utils=("test_schema", "test_faketensor"),
        )
        torch.library.opcheck(
            torch.ops.raft_msf._corr1d_lookup_alt_backward,
            (grads[0], f1, f2, coords, 3, 1, 0.25, True, True, True),
            test_utils=("test_schema", "test_faketensor"),
        )
        pyr = reference.corr1d_pyramid(f1, f2, 3)
        torch.library.opcheck(
            torch.ops.raft_msf._corr1d_lookup_backward, (grads[0], pyr, coords, 1, True, True),
            test_utils=("test_schema", "test_faketensor"),
        )
        torch.library.opcheck(
            torch.ops.raft_msf._corr1d_pyramid_backward,
            ([p.clone() for p in pyr], f1, f2, list(f1.shape), list(f2.shape), 0.25),
            test_utils=("test_schema", "test_faketensor"),
        )

    def test_determinism_and_threads(self, num_threads):
        torch.manual_seed(4)
        f1, f2, coords = _inputs(b=2, c=32, h=5, w1=24, w2=30, requires_grad=True)
        coords_list = [coords, coords + 2.5, coords - 4.1]
        weights = [torch.randn(2, 4 * 9, 5, 24) for _ in coords_list]

        def run():
            res = []
            for kind in BLOCKS:
                block = BLOCKS[kind](f1, f2, 4, 4)
                outs = [block(c) for c in coords_list]
                res += [*outs, *torch.autograd.grad(outs, (f1, f2), weights)]
            return res

        a, b = run(), run()
        assert all(torch.equal(x, y) for x, y in zip(a, b))
        torch.set_num_threads(1)
        c = run()
        assert all(torch.equal(x, y) for x, y in zip(a, c))  # row/query-owned writes

    def test_reference_mode_keeps_gradients(self):
        f1, f2, coords = _inputs(requires_grad=True)
        block_fused = CorrBlock1D(f1, f2, 3, 2)  # built on the kernels, called under the reference
        with reference_mode():
            outs = [BLOCKS[k](f1, f2, 3, 2)(coords) for k in BLOCKS] + [block_fused(coords)]
            raw = corr1d_lookup_alt(f1, f2, coords, 3, 2)
        want = torch.autograd.grad(_raft_stereo(f1, f2, [coords], 3, 2)[0].sum(), (f1, f2))
        for out in outs + [raw]:
            got = torch.autograd.grad(out.sum(), (f1, f2))
            for a, b in zip(got, want):
                assert_close(a, b, scale=10)

    def test_deferred_backward_modes(self):
        torch.manual_seed(5)
        f1, f2, coords = _inputs(requires_grad=True)
        coords_list = [coords + t for t in range(3)]
        weights = [torch.randn(2, 3 * 5, 3, 13) for _ in coords_list]
        ref = _grads(_raft_stereo(f1, f2, coords_list, 3, 2), (f1, f2), weights)
        block = CorrBlock1D(f1, f2, 3, 2)
        outs = [block(c) for c in coords_list]
        loss = sum((o * w).sum() for o, w in zip(outs, weights))
        first = torch.autograd.grad(loss, (f1, f2), retain_graph=True)
        again = torch.autograd.grad(loss, (f1, f2))
        for a, b, r in zip(first, again, ref):
            assert torch.equal(a, b)
            assert_close(a, r, scale=10)
        # an unused lookup, an expanded gradient (mean), one map only
        block = CorrBlock1D(f1.detach(), f2, 3, 2)
        outs = [block(c) for c in coords_list]
        (g,) = torch.autograd.grad(outs[0].mean() + (outs[2] * weights[2]).sum(), (f2,))
        rb = CorrBlock1D(f1.detach(), f2, 3, 2, fused_backward=False)
        routs = [rb(c) for c in coords_list]
        (gr,) = torch.autograd.grad(routs[0].mean() + (routs[2] * weights[2]).sum(), (f2,))
        assert_close(g, gr, scale=10)
        with pytest.raises(RuntimeError, match="double backward"):
            out = CorrBlock1D(f1, f2, 3, 2)(coords)
            torch.autograd.grad(out.sum(), (f1,), create_graph=True)

    def test_no_grad_eval(self):
        f1, f2, coords = _inputs(requires_grad=True)
        block = CorrBlock1D(f1, f2, 3, 2)
        with torch.no_grad():
            out = block(coords)
        assert not out.requires_grad
        assert_close(out, _raft_stereo(f1, f2, [coords], 3, 2)[0].detach())

    @pytest.mark.parametrize("ref", [False, True])
    @pytest.mark.parametrize(
        "call,match",
        [
            (lambda f1, f2, c: CorrBlock1D(f1[0], f2), r"fmap1 must be a 4-D \(B, C, H, W1\) tensor, got 3-D"),
            (lambda f1, f2, c: CorrBlock1D(f1, f2[:, :, :2]), r"same height H \(rectified rows\), got 3 and 2"),
            (lambda f1, f2, c: CorrBlock1D(f1, f2[:, :4]), "same channel count, got 6 and 4"),
            (lambda f1, f2, c: CorrBlock1D(f1, f2, 6), "W2 = 27 must be at least 32"),
            (lambda f1, f2, c: CorrBlock1D(f1, f2, 2, -1), "radius must be >= 0, got -1"),
            (lambda f1, f2, c: CorrBlock1D(f1, f2, 0), "num_levels must be >= 1, got 0"),
            (lambda f1, f2, c: CorrBlock1D(f1, f2.double()), "same dtype"),
            (lambda f1, f2, c: CorrBlock1D(f1, f2)(c[:, :, :2]), r"\(B, H, W1\) = \(2, 3, 13\) to match fmap1"),
            (lambda f1, f2, c: CorrBlock1D(f1, f2)(c.long()), "coords must be a floating-point tensor"),
            (lambda f1, f2, c: corr1d_lookup_alt(f1, f2, c[:, :0]), r"coords must have size\(1\) = 1 \(x\) or 2"),
            (lambda f1, f2, c: corr1d_lookup(corr1d_pyramid(f1, f2, 2), c[1:]), r"pyramid\[0\] must have first dim"),
            (lambda f1, f2, c: corr1d_lookup([p[None] for p in corr1d_pyramid(f1, f2, 2)], c), r"pyramid\[0\] must be a 2-D"),
        ],
    )
    def test_errors(self, call, match, ref):
        f1, f2, coords = _inputs()
        with reference_mode(ref), pytest.raises((ValueError, TypeError), match=match):
            call(f1, f2, coords)

    def test_cpp_errors(self):
        f1, f2, coords = _inputs()
        ops = torch.ops.raft_msf
        with pytest.raises(RuntimeError, match=r"same height H \(rectified rows\), got 3 and 2"):
            ops.corr1d_pyramid(f1, f2[:, :, :2], 2, 1.0)
        with pytest.raises(RuntimeError, match="W2 = 27 must be at least 32"):
            ops.corr1d_pyramid(f1, f2, 6, 1.0)
        pyr = ops.corr1d_pyramid(f1, f2, 2, 1.0)
        with pytest.raises(RuntimeError, match=r"pyramid\[1\] must have first dim B\*H\*W1 = 78"):
            ops.corr1d_lookup([pyr[0], pyr[1][:5]], coords, 1)
        with pytest.raises(RuntimeError, match=r"coords must have size\(1\) = 1 \(x\) or 2 \(x, y\), got 3"):
            ops.corr1d_lookup(pyr, torch.cat([coords, coords[:, :1]], 1), 1)
        with pytest.raises(RuntimeError, match="radius must be >= 0, got -2"):
            ops.corr1d_lookup_alt(f1, f2, coords, 2, -2, 1.0)
        with pytest.raises(RuntimeError, match="same dtype"):
            ops.corr1d_lookup(pyr, coords.double(), 1)
        with pytest.raises(RuntimeError, match=r"grads\[0\] must have shape \(2, 6, 3, 13\)"):
            ops._corr1d_block_backward([torch.zeros(2, 5, 3, 13)], [coords], f1, f2, 2, 1, 1.0, True, True)

    @settings(max_examples=20, deadline=None)
    @given(
        b=st.integers(0, 2), c=st.integers(1, 4), h=st.integers(1, 3), w1=st.integers(1, 6), w2=st.integers(1, 13),
        radius=st.integers(0, 4), levels=st.integers(1, 4), spread=st.sampled_from([0.0, 3.0, 40.0, 1e6]),
        seed=st.integers(0, 2**16),
    )
    def test_fuzz(self, b, c, h, w1, w2, radius, levels, spread, seed):
        levels = min(levels, w2.bit_length())
        torch.manual_seed(seed)
        f1, f2, coords = _inputs(b, c, h, w1, w2, spread=spread, requires_grad=True)
        if coords.numel():
            coords.view(-1)[0] = float("nan")
        ref = reference.corr1d_lookup_alt(f1, f2, coords, levels, radius)
        w = torch.randn_like(ref)
        gr = _grads([ref], (f1, f2), [w])
        for kind in BLOCKS:
            out = BLOCKS[kind](f1, f2, levels, radius)(coords)
            assert_close(out, ref, scale=10)
            for a, r in zip(_grads([out], (f1, f2), [w]), gr):
                assert_close(a, r, scale=10)


@pytest.mark.slow
def test_benchmark_quick_runs(tmp_path):
    """benchmarks/corr_lookup_1d.py --quick: checks every case against RAFT-Stereo, writes its JSON."""
    import subprocess
    import sys
    from pathlib import Path

    root = Path(__file__).resolve().parents[2]
    out = tmp_path / "r.json"
    res = subprocess.run(
        [sys.executable, str(root / "benchmarks" / "corr_lookup_1d.py"), "--quick", "--out", str(out)],
        capture_output=True, text=True, timeout=300, cwd=root,
    )
    assert res.returncode == 0, res.stdout + res.stderr
    assert out.is_file() and "train_step_fused" in out.read_text()
