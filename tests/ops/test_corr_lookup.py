"""corr_lookup and CorrBlock: kernel vs reference, RAFT's channel order, gradients, opcheck, errors."""

import pytest
import torch
import torch.nn.functional as F
from hypothesis import given, settings
from hypothesis import strategies as st

from raft_msf.ops import CorrBlock, corr_lookup, reference, reference_mode
from tests._testing import assert_close, gradcheck64, pixel_grid


def _setup(b=2, c=5, h1=6, w1=7, h2=8, w2=9, levels=3, dtype=torch.float32, spread=4.0):
    f1 = torch.randn(b, c, h1, w1, dtype=dtype)
    f2 = torch.randn(b, c, h2, w2, dtype=dtype)
    pyramid = reference.corr_pyramid(f1, f2, levels)
    coords = pixel_grid(b, h1, w1, dtype) + spread * torch.randn(b, 2, h1, w1, dtype=dtype)
    return f1, f2, pyramid, coords


def _raft_lookup(pyramid, coords, radius):
    """RAFT core/corr.py CorrBlock.__call__ (grid_sample formulation), written out here."""
    r = radius
    coords = coords.permute(0, 2, 3, 1)
    batch, h1, w1, _ = coords.shape
    out = []
    for i, corr in enumerate(pyramid):
        corr = corr.unsqueeze(1)
        dx = torch.linspace(-r, r, 2 * r + 1, dtype=coords.dtype)
        dy = torch.linspace(-r, r, 2 * r + 1, dtype=coords.dtype)
        delta = torch.stack(torch.meshgrid(dy, dx, indexing="ij"), dim=-1)
        centroid = coords.reshape(batch * h1 * w1, 1, 1, 2) / 2**i
        grid = centroid + delta.view(1, 2 * r + 1, 2 * r + 1, 2)
        H, W = corr.shape[-2:]
        xg, yg = grid.split([1, 1], dim=-1)
        xg = 2 * xg / (W - 1) - 1
        yg = 2 * yg / (H - 1) - 1
        sampled = F.grid_sample(corr, torch.cat([xg, yg], dim=-1), align_corners=True)
        out.append(sampled.view(batch, h1, w1, -1))
    return torch.cat(out, dim=-1).permute(0, 3, 1, 2).contiguous()


class TestCorrLookup:
    @pytest.mark.parametrize("permuted", [False, True])
    @pytest.mark.parametrize("radius", [0, 1, 3])
    def test_values_and_grads(self, dtype, permuted, radius):
        _, _, pyramid, coords = _setup(dtype=dtype)
        if permuted:
            pyramid = [p.transpose(1, 2).contiguous().transpose(1, 2) for p in pyramid]
            coords = coords.permute(0, 1, 3, 2).contiguous().permute(0, 1, 3, 2)
        pyramid = [p.detach().requires_grad_() for p in pyramid]
        coords = coords.detach().requires_grad_()
        out = corr_lookup(pyramid, coords, radius)
        ref = reference.corr_lookup(pyramid, coords, radius)
        assert out.shape == (2, 3 * (2 * radius + 1) ** 2, 6, 7) and out.dtype == dtype
        assert_close(out, ref)
        g = torch.randn_like(out)
        ga = torch.autograd.grad(out, [*pyramid, coords], g)
        gr = torch.autograd.grad(ref, [*pyramid, coords], g)
        for a, b in zip(ga, gr):
            assert_close(a, b, scale=10)

    def test_raft_channel_order(self):
        _, _, pyramid, coords = _setup(b=1, h1=5, w1=6, h2=24, w2=32, levels=4, spread=2.0)
        coords = coords + torch.tensor([8.0, 6.0]).view(1, 2, 1, 1)  # keep windows mostly inside
        out = corr_lookup(pyramid, coords, 4)
        assert_close(out, _raft_lookup(pyramid, coords, 4), scale=5)
        # worked channels: c = 81*l + 9*(ox + 4) + (oy + 4)
        n = 2 * 6 + 3
        x, y = coords[0, 0, 2, 3].item(), coords[0, 1, 2, 3].item()
        for level, ox, oy, c in [(0, -4, -3, 1), (1, 1, 0, 130), (2, 0, 0, 81 * 2 + 40)]:
            pt = torch.tensor([[[[x / 2**level + ox, y / 2**level + oy]]]], dtype=torch.float32)
            one = reference.bilinear_sample(pyramid[level][n].view(1, 1, *pyramid[level].shape[-2:]), pt.permute(0, 3, 1, 2))[0]
            assert_close(out[0, c, 2, 3], one.view(()))

    def test_out_of_range_nan_inf(self, dtype):
        _, _, pyramid, coords = _setup(dtype=dtype)
        coords[0, 0, 0, 0] = float("nan")
        coords[0, 1, 1, 1] = float("inf")
        coords[1, 0, 2, 2] = -float("inf")
        coords[1, 1, 3, 3] = 1e30
        coords[0, 0, 4, 4] = -1e9
        coords[1, 0, 5, 5] = 8.7  # partly outside
        coords = coords.requires_grad_()
        pyramid = [p.requires_grad_() for p in pyramid]
        out = corr_lookup(pyramid, coords, 2)
        ref = reference.corr_lookup(pyramid, coords, 2)
        assert torch.isfinite(out).all()
        assert_close(out, ref)
        assert (out[0, :, 0, 0] == 0).all() and (out[1, :, 3, 3] == 0).all()
        g = torch.autograd.grad(out.sum(), [*pyramid, coords])
        gr = torch.autograd.grad(ref.sum(), [*pyramid, coords])
        for a, b in zip(g, gr):
            assert torch.isfinite(a).all()
            assert_close(a, b, scale=10)

    def test_size_one_levels_finite(self):
        _, _, pyramid, coords = _setup(b=1, h1=3, w1=3, h2=8, w2=8, levels=4, spread=1.0)
        assert pyramid[-1].shape[-2:] == (1, 1)
        out = corr_lookup(pyramid, coords, 2)
        assert torch.isfinite(out).all()
        assert_close(out, reference.corr_lookup(pyramid, coords, 2))

    def test_empty_batch(self):
        _, _, pyramid, coords = _setup(b=0)
        coords.requires_grad_()
        out = corr_lookup(pyramid, coords, 1)
        assert out.shape == (0, 27, 6, 7)
        out.sum().backward()
        assert coords.grad.shape == coords.shape

    @pytest.mark.grad
    @pytest.mark.parametrize("seed", [0, 1, 2])
    def test_gradcheck(self, seed):
        torch.manual_seed(seed)
        _, _, pyramid, coords = _setup(b=2, c=2, h1=2, w1=3, h2=5, w2=4, levels=2, dtype=torch.float64, spread=2.0)
        coords = coords + 0.1234  # stay away from the integer kinks of bilinear sampling
        pyramid = [p.detach().requires_grad_() for p in pyramid]
        coords.requires_grad_()
        assert gradcheck64(lambda c, a, b: corr_lookup([a, b], c, 1), (coords, *pyramid))

    @pytest.mark.parametrize("requires_grad", [False, True])
    def test_opcheck(self, requires_grad):
        _, _, pyramid, coords = _setup(b=2, c=2, h1=3, w1=4, h2=5, w2=6, levels=2)
        pyramid = [p.detach().requires_grad_(requires_grad) for p in pyramid]
        coords.requires_grad_(requires_grad)
        torch.library.opcheck(torch.ops.raft_msf.corr_lookup, (pyramid, coords, 1))

    def test_determinism_and_threads(self, num_threads):
        _, _, pyramid, coords = _setup(b=2, h1=12, w1=13)
        pyramid = [p.requires_grad_() for p in pyramid]
        g = torch.randn(2, 3 * 49, 12, 13)

        def run():
            out = corr_lookup(pyramid, coords, 3)
            return (out, *torch.autograd.grad(out, pyramid, g))

        a, b = run(), run()
        assert all(torch.equal(x, y) for x, y in zip(a, b))
        torch.set_num_threads(1)
        c = run()
        assert all(torch.equal(x, y) for x, y in zip(a, c))  # query-owned writes: bit-identical

    @pytest.mark.parametrize("ref", [False, True])
    @pytest.mark.parametrize(
        "make,match",
        [
            (lambda p, c: (p[0], c, 1), "pyramid must be a list of tensors"),
            (lambda p, c: ([], c, 1), "pyramid must hold at least one level"),
            (lambda p, c: (p, c[:, :1], 1), r"coords must have size\(1\) \(x, y\) = 2, got 1"),
            (lambda p, c: (p, c[0], 1), r"coords must be a 4-D \(B, 2, H1, W1\) tensor, got 3-D"),
            (lambda p, c: (p, c, -1), "radius must be >= 0, got -1"),
            (lambda p, c: ([p[0][:-1]], c, 1), r"pyramid\[0\] must have first dim B\*H1\*W1 = 84"),
            (lambda p, c: ([p[0][0]], c, 1), r"pyramid\[0\] must be a 3-D"),
            (lambda p, c: (p, c.double(), 1), "same dtype"),
        ],
    )
    def test_errors(self, make, match, ref):
        _, _, pyramid, coords = _setup()
        with reference_mode(ref), pytest.raises((ValueError, TypeError), match=match):
            corr_lookup(*make(pyramid, coords))

    def test_cpp_errors(self):
        _, _, pyramid, coords = _setup()
        with pytest.raises(RuntimeError, match=r"pyramid\[1\] must have first dim B\*H1\*W1 = 84"):
            torch.ops.raft_msf.corr_lookup([pyramid[0], pyramid[1][:3]], coords, 1)
        with pytest.raises(RuntimeError, match="radius must be >= 0, got -2"):
            torch.ops.raft_msf.corr_lookup(pyramid, coords, -2)
        with pytest.raises(RuntimeError, match="must have the same dtype"):
            torch.ops.raft_msf.corr_lookup(pyramid, coords.double(), 1)

    @settings(max_examples=25, deadline=None)
    @given(
        b=st.integers(0, 2), c=st.integers(1, 4), h1=st.integers(1, 5), w1=st.integers(1, 5),
        h2=st.integers(1, 9), w2=st.integers(1, 9), radius=st.integers(0, 3), levels=st.integers(1, 4),
        spread=st.sampled_from([0.0, 3.0, 50.0, 1e6]), seed=st.integers(0, 2**16),
    )
    def test_fuzz(self, b, c, h1, w1, h2, w2, radius, levels, spread, seed):
        levels = min(levels, 1 + min(h2, w2).bit_length() - 1)
        torch.manual_seed(seed)
        _, _, pyramid, coords = _setup(b, c, h1, w1, h2, w2, levels, spread=spread)
        if coords.numel():
            coords.view(-1)[0] = float("nan")
        out = corr_lookup(pyramid, coords, radius)
        assert_close(out, reference.corr_lookup(pyramid, coords, radius), scale=10)


class TestCorrBlock:
    @pytest.mark.parametrize("fused", [False, True, "per_lookup"])
    def test_matches_raft(self, fused):
        f1 = torch.randn(2, 8, 6, 7, requires_grad=True)
        f2 = torch.randn(2, 8, 6, 7, requires_grad=True)
        coords = (pixel_grid(2, 6, 7) + 2 * torch.randn(2, 2, 6, 7)).requires_grad_()
        block = CorrBlock(f1, f2, num_levels=2, radius=2, fused_backward=fused)
        assert block.out_channels == 2 * 25
        outs = [block(coords), block(coords + 0.5)]
        with reference_mode():
            rblock = CorrBlock(f1, f2, num_levels=2, radius=2)
            routs = [rblock(coords), rblock(coords + 0.5)]
        g = [torch.randn_like(o) for o in outs]
        ga = torch.autograd.grad(outs, (f1, f2, coords), g)
        gr = torch.autograd.grad(routs, (f1, f2, coords), g)
        for o, r in zip(outs, routs):
            assert_close(o, r)
        for a, b in zip(ga, gr):
            assert_close(a, b, scale=10)

    def test_no_grad_eval(self):
        f1, f2 = torch.randn(1, 4, 5, 6), torch.randn(1, 4, 5, 6)
        with torch.no_grad():
            out = CorrBlock(f1, f2, 2, 1, fused_backward=True)(pixel_grid(1, 5, 6))
        assert out.shape == (1, 18, 5, 6)

    def test_fused_opcheck(self):
        f1 = torch.randn(1, 3, 3, 4, requires_grad=True)
        f2 = torch.randn(1, 3, 4, 4, requires_grad=True)
        block = CorrBlock(f1, f2, 2, 1, fused_backward="per_lookup")
        coords = pixel_grid(1, 3, 4).requires_grad_()
        torch.library.opcheck(
            torch.ops.raft_msf._corr_lookup_fused,
            (block.corr_pyramid, block._fused()[0].detach().requires_grad_(),
             [t.detach().requires_grad_() for t in block._fused()[1]], coords, 1),
        )

    @pytest.mark.grad
    @pytest.mark.parametrize("fused", [True, "per_lookup"])
    def test_fused_gradcheck(self, fused):
        f1 = torch.randn(1, 2, 2, 3, dtype=torch.float64, requires_grad=True)
        f2 = torch.randn(1, 2, 4, 4, dtype=torch.float64, requires_grad=True)
        coords = (pixel_grid(1, 2, 3, torch.float64) + 0.37).requires_grad_()

        def fn(a, b, c):
            return CorrBlock(a, b, 2, 1, fused_backward=fused)(c)

        assert gradcheck64(fn, (f1, f2, coords))


def _block_grads(f1, f2, coords_list, weights, levels=3, radius=2, **kw):
    """fmap gradients of sum_t <weights[t], block(coords_list[t])> (weights may be expanded)."""
    block = CorrBlock(f1, f2, levels, radius, **kw)
    outs = [block(c) for c in coords_list]
    return torch.autograd.grad(outs, (f1, f2), weights)


class TestCorrBlockDeferred:
    """The default (deferred one-pass) backward of CorrBlock."""

    def _inputs(self, b=2, c=6, h1=5, w1=7, h2=9, w2=11, n=4, dtype=torch.float32, spread=3.0):
        f1 = torch.randn(b, c, h1, w1, dtype=dtype, requires_grad=True)
        f2 = torch.randn(b, c, h2, w2, dtype=dtype, requires_grad=True)
        # different centres per lookup, some far outside the map
        coords = [pixel_grid(b, h1, w1, dtype) + spread * (t + 1) * torch.randn(b, 2, h1, w1, dtype=dtype) for t in range(n)]
        coords[-1].view(-1)[:3] = torch.tensor([float("nan"), 1e9, -40.0], dtype=dtype)
        weights = [torch.randn(b, 3 * 25, h1, w1, dtype=dtype) for _ in range(n)]
        return f1, f2, coords, weights

    @pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
    def test_matches_reference_several_lookups(self, dtype):
        torch.manual_seed(0)
        f1, f2, coords, weights = self._inputs(dtype=dtype)
        with reference_mode():
            ref = _block_grads(f1, f2, coords, weights)
        got = _block_grads(f1, f2, coords, weights)
        dense = _block_grads(f1, f2, coords, weights, fused_backward=False)
        for a, r, d in zip(got, ref, dense):
            assert_close(a, r, scale=10)
            assert_close(d, r, scale=10)

    def test_expanded_and_noncontiguous_grads(self):
        torch.manual_seed(1)
        f1, f2, coords, _ = self._inputs(n=3)
        weights = [torch.ones(()).expand(2, 75, 5, 7), torch.randn(2, 5, 7, 75).permute(0, 3, 1, 2),
                   torch.randn(2, 75, 5, 7)]
        got = _block_grads(f1, f2, coords, weights)
        ref = _block_grads(f1, f2, coords, [w.contiguous() for w in weights], fused_backward=False)
        for a, r in zip(got, ref):
            assert_close(a, r, scale=10)

    def test_deterministic(self):
        torch.manual_seed(2)
        f1, f2, coords, weights = self._inputs(b=1, c=32, h1=12, w1=16, h2=12, w2=16)
        first = _block_grads(f1, f2, coords, weights)
        for _ in range(2):
            again = _block_grads(f1, f2, coords, weights)
            for a, b in zip(first, again):
                assert torch.equal(a, b)

    def test_loss_through_sum_and_unused_lookup(self):
        torch.manual_seed(3)
        f1, f2, coords, weights = self._inputs(n=3)
        block = CorrBlock(f1, f2, 3, 2)
        outs = [block(c) for c in coords]  # outs[1] is never used
        (outs[0] * weights[0]).sum().add((outs[2] * weights[2]).sum()).backward()
        got = (f1.grad.clone(), f2.grad.clone())
        ref = _block_grads(f1, f2, [coords[0], coords[2]], [weights[0], weights[2]], fused_backward=False)
        for a, r in zip(got, ref):
            assert_close(a, r, scale=10)

    def test_retain_graph_and_separate_passes(self):
        torch.manual_seed(4)
        f1, f2, coords, weights = self._inputs(n=2)
        block = CorrBlock(f1, f2, 3, 2)
        outs = [block(c) for c in coords]
        loss0, loss1 = (outs[0] * weights[0]).sum(), (outs[1] * weights[1]).sum()
        g_first = torch.autograd.grad(loss0, (f1, f2), retain_graph=True)
        g_again = torch.autograd.grad(loss0, (f1, f2), retain_graph=True)
        g_other = torch.autograd.grad(loss1, (f1, f2))
        ref0 = _block_grads(f1, f2, coords[:1], weights[:1], fused_backward=False)
        ref1 = _block_grads(f1, f2, coords[1:], weights[1:], fused_backward=False)
        for a, b, r in zip(g_first, g_again, ref0):
            assert torch.equal(a, b)
            assert_close(a, r, scale=10)
        for a, r in zip(g_other, ref1):
            assert_close(a, r, scale=10)

    def test_coords_grad_only_pass_leaves_no_stale_state(self):
        torch.manual_seed(5)
        f1, f2, coords, weights = self._inputs(n=2)
        coords = [c.requires_grad_() for c in coords]
        block = CorrBlock(f1, f2, 3, 2)
        outs = [block(c) for c in coords]
        loss = sum((o * w).sum() for o, w in zip(outs, weights))
        gc = torch.autograd.grad(loss, coords, retain_graph=True)  # never reaches the pyramid
        with reference_mode():
            rblock = CorrBlock(f1, f2, 3, 2)
            routs = [rblock(c) for c in coords]
            rloss = sum((o * w).sum() for o, w in zip(routs, weights))
            rgc = torch.autograd.grad(rloss, coords)
        for a, r in zip(gc, rgc):
            assert_close(a, r, scale=10)
        got = torch.autograd.grad(loss, (f1, f2))  # must not also count the first pass
        ref = _block_grads(f1, f2, coords, weights, fused_backward=False)
        for a, r in zip(got, ref):
            assert_close(a, r, scale=10)

    def test_only_one_map_requires_grad(self):
        torch.manual_seed(6)
        f1, f2, coords, weights = self._inputs(n=2)
        for which in (0, 1):
            a = f1.detach().requires_grad_(which == 0)
            b = f2.detach().requires_grad_(which == 1)
            target = a if which == 0 else b
            block = CorrBlock(a, b, 3, 2)
            (g,) = torch.autograd.grad([block(c) for c in coords], (target,), weights)
            rblock = CorrBlock(a, b, 3, 2, fused_backward=False)
            (r,) = torch.autograd.grad([rblock(c) for c in coords], (target,), weights)
            assert_close(g, r, scale=10)

    def test_double_backward_refused(self):
        f1, f2, coords, weights = self._inputs(n=1)
        out = CorrBlock(f1, f2, 3, 2)(coords[0])
        with pytest.raises(RuntimeError, match="double backward"):
            torch.autograd.grad((out * weights[0]).sum(), (f1, f2), create_graph=True)

    def test_bad_mode(self):
        f1, f2, _, _ = self._inputs(n=1)
        with pytest.raises(ValueError, match="fused_backward"):
            CorrBlock(f1, f2, 3, 2, fused_backward="sparse")

    def test_backward_op_fake(self):
        f1, f2, coords, weights = self._inputs(n=2)
        torch.library.opcheck(
            torch.ops.raft_msf._corr_block_backward,
            (weights, coords, f1.detach(), f2.detach(), 3, 2, 0.25, True, True),
            test_utils=("test_schema", "test_faketensor"),
        )


class TestCorrLookupChannelsLast:
    """channels_last=True: the same values, bit for bit, in channels-last memory (the snapshot's layout)."""

    @pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
    @pytest.mark.parametrize("radius", [0, 1, 4])
    def test_the_same_bits_in_channels_last_memory(self, isa, dtype, radius):
        torch.manual_seed(0)
        _, _, pyramid, coords = _setup(b=2, c=5, h1=5, w1=19, h2=9, w2=13, levels=3, dtype=dtype)
        coords[0, :, 0, 0] = float("nan")  # an inactive window: zeros in both layouts
        want = corr_lookup(pyramid, coords, radius)
        got = corr_lookup(pyramid, coords, radius, channels_last=True)
        assert got.shape == want.shape and got.is_contiguous(memory_format=torch.channels_last)
        assert torch.equal(got, want)
        with reference_mode(True):
            ref = corr_lookup(pyramid, coords, radius, channels_last=True)
        assert ref.is_contiguous(memory_format=torch.channels_last)
        assert_close(got, ref)

    def test_gradients_and_opcheck(self):
        torch.manual_seed(0)
        _, _, pyramid, coords = _setup(dtype=torch.float64)
        leaves = [t.clone().requires_grad_() for t in (*pyramid, coords)]
        for channels_last in (False, True):
            out = corr_lookup(leaves[:-1], leaves[-1], 2, channels_last=channels_last)
            grads = torch.autograd.grad(out, leaves, torch.ones_like(out))
            if channels_last:
                assert all(torch.equal(g, w) for g, w in zip(grads, want))
            want = grads
        for flag in (False, True):
            torch.library.opcheck(torch.ops.raft_msf.corr_lookup.default,
                                  ([t.detach().clone().requires_grad_() for t in pyramid], coords.clone(), 2, flag))

    def test_gradcheck(self):
        torch.manual_seed(0)
        _, _, pyramid, _ = _setup(b=1, c=2, h1=2, w1=3, h2=4, w2=5, levels=2, dtype=torch.float64)
        coords = pixel_grid(1, 2, 3, torch.float64) + 0.3 + 0.4 * torch.rand(1, 2, 2, 3, dtype=torch.float64)
        leaves = [t.clone().requires_grad_() for t in (*pyramid, coords)]
        assert torch.autograd.gradcheck(lambda l0, l1, c: corr_lookup([l0, l1], c, 1, channels_last=True), leaves,
                                        eps=1e-6, atol=1e-6)

    @pytest.mark.parametrize("mode", [True, "per_lookup", False])
    @pytest.mark.parametrize("grad", [False, True])
    def test_blocks_take_the_flag(self, mode, grad):
        from raft_msf.ops import AlternateCorrBlock

        torch.manual_seed(0)
        f1, f2, _, coords = _setup()
        with torch.set_grad_enabled(grad):
            a, b = f1.clone().requires_grad_(grad), f2.clone().requires_grad_(grad)
            block = CorrBlock(a, b, 3, 2, fused_backward=mode)
            want, got = block(coords), block(coords, channels_last=True)
            assert got.is_contiguous(memory_format=torch.channels_last) and torch.equal(got, want)
            alt = AlternateCorrBlock(a, b, 3, 2)
            got_alt = alt(coords, channels_last=True)
            assert got_alt.is_contiguous(memory_format=torch.channels_last) and torch.equal(got_alt, alt(coords))
