"""raft_msf.ops.warp_by_scene_flow: the fused kernel against the reference and the unfused ops."""

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from raft_msf.ops import bilinear_sample, project_scene_flow, reference, reference_mode, warp_by_scene_flow

DTYPES = [torch.float32, torch.float64]
# the kernel's coordinates differ from the reference's by float rounding (~1e-4 px in float32),
# which moves a sample by ~|gradient| * 1e-4
TOL = {torch.float32: dict(rtol=1e-4, atol=2e-4), torch.float64: dict(rtol=1e-9, atol=1e-9)}


def intrinsics(b, h, w, dtype, seed=0):
    g = torch.Generator().manual_seed(seed)
    fx = 0.87 * w * (1 + 0.1 * torch.rand(b, generator=g, dtype=dtype))
    K = torch.zeros(b, 3, 3, dtype=dtype)
    K[:, 0, 0], K[:, 1, 1] = fx, fx * 1.02
    K[:, 0, 2], K[:, 1, 2], K[:, 2, 2] = (w - 1) / 2, (h - 1) / 2, 1
    return K


def scene(b, c, h, w, dtype, seed=0, sf_scale=0.5):
    """Image (B, C, H, W), disp in [0.02, 0.25], sf ~ N(0, sf_scale) m, K: points land in and out of the map."""
    g = torch.Generator().manual_seed(seed)
    image = torch.randn(b, c, h, w, generator=g, dtype=dtype)
    disp = 0.02 + 0.23 * torch.rand(b, 1, h, w, generator=g, dtype=dtype)
    sf = sf_scale * torch.randn(b, 3, h, w, generator=g, dtype=dtype)
    return image, disp, sf, intrinsics(b, h, w, dtype, seed)


def grads(fn, inputs, seed=1):
    inputs = [t.detach().clone().requires_grad_(True) for t in inputs]
    warped, mask = fn(*inputs)
    g = torch.randn(warped.shape, generator=torch.Generator().manual_seed(seed), dtype=warped.dtype)
    return (warped, mask), torch.autograd.grad((warped * g).sum(), inputs)


class TestWarpBySceneFlow:
    @pytest.mark.parametrize("dtype", DTYPES)
    @pytest.mark.parametrize("shape", [(2, 3, 6, 9), (1, 6, 5, 5), (2, 1, 1, 7), (1, 2, 7, 1), (1, 1, 1, 1)])
    def test_values(self, dtype, shape):
        image, disp, sf, K = scene(*shape, dtype=dtype, seed=sum(shape))
        warped, mask = warp_by_scene_flow(image, disp, sf, K)
        ref_warped, ref_mask = reference.warp_by_scene_flow(image, disp, sf, K)
        assert warped.shape == image.shape and mask.shape == (shape[0], 1, *shape[2:])
        torch.testing.assert_close(warped, ref_warped, **TOL[dtype])
        torch.testing.assert_close(mask, ref_mask, rtol=0, atol=0)

    @pytest.mark.parametrize("dtype", DTYPES)
    def test_equals_unfused_kernels(self, dtype):
        image, disp, sf, K = scene(2, 3, 8, 10, dtype, seed=11)
        coords, _ = project_scene_flow(disp, sf, K, 0.5, 0.01, 50.0)
        samples, mask = bilinear_sample(image, coords)
        warped, warped_mask = warp_by_scene_flow(image, disp, sf, K, 0.5, 0.01, 50.0)
        assert torch.equal(warped, samples) and torch.equal(warped_mask, mask)

    @pytest.mark.parametrize("dtype", DTYPES)
    @pytest.mark.parametrize("channels", [3, 6])
    def test_backward(self, dtype, channels):
        image, disp, sf, K = scene(2, channels, 6, 8, dtype, seed=channels)
        fn = lambda i, d, s: warp_by_scene_flow(i, d, s, K)  # noqa: E731
        ref = lambda i, d, s: reference.warp_by_scene_flow(i, d, s, K)  # noqa: E731
        (_, _), got = grads(fn, [image, disp, sf])
        (_, _), expected = grads(ref, [image, disp, sf])
        for a, r in zip(got, expected):
            torch.testing.assert_close(a, r, **TOL[dtype])

    @pytest.mark.parametrize("which", [(0,), (1,), (2,), (1, 2), (0, 2)])
    def test_gradient_of_some_inputs(self, which):
        image, disp, sf, K = scene(2, 2, 4, 5, torch.float64, seed=12)
        results = []
        for fn in (warp_by_scene_flow, reference.warp_by_scene_flow):
            inputs = [image.clone(), disp.clone(), sf.clone()]
            for i in which:
                inputs[i].requires_grad_(True)
            warped, _ = fn(*inputs, K)
            results.append(torch.autograd.grad(warped.square().sum(), [inputs[i] for i in which]))
        for a, r in zip(*results):
            torch.testing.assert_close(a, r, **TOL[torch.float64])

    def test_image_of_another_size(self):
        image, disp, sf, K = scene(2, 3, 6, 8, torch.float64, seed=13)
        big = torch.randn(2, 3, 9, 11, dtype=torch.float64)
        (w, m), got = grads(lambda i, d, s: warp_by_scene_flow(i, d, s, K), [big, disp, sf])
        (rw, rm), expected = grads(lambda i, d, s: reference.warp_by_scene_flow(i, d, s, K), [big, disp, sf])
        assert w.shape == (2, 3, 6, 8)
        torch.testing.assert_close(m, rm, rtol=0, atol=0)
        for a, r in zip(got, expected):
            torch.testing.assert_close(a, r, **TOL[torch.float64])

    @pytest.mark.parametrize("dtype", DTYPES)
    def test_non_contiguous(self, dtype):
        image, disp, sf, K = scene(2, 3, 6, 7, dtype, seed=14)
        nc = [t.permute(0, 2, 3, 1).contiguous().permute(0, 3, 1, 2) for t in (image, disp, sf)]
        assert not nc[0].is_contiguous()
        (w, m), got = grads(lambda i, d, s: warp_by_scene_flow(i, d, s, K), nc)
        (rw, rm), expected = grads(lambda i, d, s: reference.warp_by_scene_flow(i, d, s, K), [image, disp, sf])
        torch.testing.assert_close(w, rw, **TOL[dtype])
        for a, r in zip(got, expected):
            torch.testing.assert_close(a, r, **TOL[dtype])

    def test_identity_warp(self):
        # zero scene flow maps every pixel to itself: the warp returns the image, mask all ones
        image, disp, _, K = scene(2, 3, 5, 6, torch.float64, seed=15)
        warped, mask = warp_by_scene_flow(image, disp, torch.zeros(2, 3, 5, 6, dtype=torch.float64), K)
        torch.testing.assert_close(warped, image, rtol=1e-9, atol=1e-9)
        assert mask.eq(1).all()

    def test_non_finite_and_behind_camera(self):
        image, disp, sf, K = scene(1, 2, 4, 6, torch.float64, seed=16)
        disp[0, 0, 0, :2] = float("nan")
        disp[0, 0, 1, 0] = 0.0
        sf[0, 2, 2, :] = -100.0  # behind the camera
        sf[0, 0, 3, 0] = float("inf")
        sf[0, 1, 3, 1] = 1e30
        (w, m), got = grads(lambda i, d, s: warp_by_scene_flow(i, d, s, K), [image, disp, sf])
        (rw, rm), expected = grads(lambda i, d, s: reference.warp_by_scene_flow(i, d, s, K), [image, disp, sf])
        torch.testing.assert_close(w, rw, **TOL[torch.float64])
        torch.testing.assert_close(m, rm, rtol=0, atol=0)
        assert torch.isfinite(w).all() and m[0, 0, 2].eq(0).all()
        finite = torch.isfinite(expected[1])
        torch.testing.assert_close(got[0], expected[0], **TOL[torch.float64])
        torch.testing.assert_close(got[1][finite], expected[1][finite], **TOL[torch.float64])

    @pytest.mark.parametrize("seed", [0, 1, 2])
    def test_gradcheck(self, seed):
        image, disp, sf, K = scene(2, 2, 4, 5, torch.float64, seed=seed, sf_scale=0.3)
        inputs = tuple(t.requires_grad_(True) for t in (image, disp, sf))
        assert torch.autograd.gradcheck(lambda i, d, s: warp_by_scene_flow(i, d, s, K)[0], inputs)

    def test_empty_batch(self):
        image, disp, sf, K = scene(0, 3, 4, 5, torch.float32)
        inputs = [t.requires_grad_(True) for t in (image, disp, sf)]
        warped, mask = warp_by_scene_flow(*inputs, K)
        assert warped.shape == (0, 3, 4, 5) and mask.shape == (0, 1, 4, 5)
        warped.sum().backward()
        assert all(t.grad.shape == t.shape for t in inputs)

    @pytest.mark.parametrize("batch", [1, 2])
    def test_deterministic(self, batch):
        image, disp, sf, K = scene(batch, 3, 24, 32, torch.float32, seed=17, sf_scale=2.0)
        fn = lambda i, d, s: warp_by_scene_flow(i, d, s, K)  # noqa: E731
        (_, _), first = grads(fn, [image, disp, sf])
        (_, _), again = grads(fn, [image, disp, sf])
        assert all(torch.equal(a, b) for a, b in zip(first, again))
        previous = torch.get_num_threads()
        try:
            torch.set_num_threads(1)
            (_, _), single = grads(fn, [image, disp, sf])
        finally:
            torch.set_num_threads(previous)
        for a, b in zip(single, first):
            torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-5)
        assert torch.equal(single[1], first[1]) and torch.equal(single[2], first[2])

    @pytest.mark.parametrize("requires_grad", [False, True])
    @pytest.mark.parametrize("dtype", DTYPES)
    def test_opcheck(self, requires_grad, dtype):
        image, disp, sf, K = scene(2, 3, 3, 4, dtype, seed=18)
        args = tuple(t.requires_grad_(requires_grad) for t in (image, disp, sf)) + (K, 0.54, 1e-3, 80.0)
        torch.library.opcheck(torch.ops.raft_msf.warp_by_scene_flow.default, args)

    @pytest.mark.parametrize("flags", [(True, True), (True, False), (False, True)])
    def test_opcheck_backward_op(self, flags):
        image, disp, sf, K = scene(2, 3, 3, 4, torch.float64, seed=19)
        grad = torch.randn(2, 3, 3, 4, dtype=torch.float64)
        torch.library.opcheck(torch.ops.raft_msf._warp_by_scene_flow_backward.default,
                              (grad, image if flags[1] else None, disp, sf, K, 3, 4, 0.54, 1e-3, 80.0, *flags))


BAD_CASES = [
    (lambda i, d, s, K: (i[0], d, s, K), "image must be a 4-D (B, C, H, W) tensor, got 3-D"),
    (lambda i, d, s, K: (i[:1], d, s, K), "image and disp must have the same batch size, got 1 and 2"),
    (lambda i, d, s, K: (i.double(), d, s, K), "image and disp must have the same dtype"),
    (lambda i, d, s, K: (i, d, s[:, :1], K), "sf must have channels (dim 1) = 3, got 1"),
    (lambda i, d, s, K: (i, d, s, K[:, :, :2]), "K must be a (B, 3, 3) intrinsics tensor"),
    (lambda i, d, s, K: (i, d[:1], s, K), "disp and sf must have the same batch size"),
]


class TestWarpErrors:
    @pytest.mark.parametrize("forced_reference", [False, True])
    @pytest.mark.parametrize("make, message", BAD_CASES)
    def test_bad_arguments(self, make, message, forced_reference):
        image, disp, sf, K = scene(2, 3, 4, 5, torch.float32)
        with reference_mode(forced_reference):
            with pytest.raises(RuntimeError) as info:
                warp_by_scene_flow(*make(image, disp, sf, K))
        assert message in str(info.value)

    def test_bad_depth_range(self):
        image, disp, sf, K = scene(1, 3, 4, 5, torch.float32)
        with pytest.raises(RuntimeError, match="max_depth must be finite and greater than min_depth"):
            warp_by_scene_flow(image, disp, sf, K, min_depth=10.0, max_depth=1.0)
        with pytest.raises(RuntimeError, match="baseline must be a positive finite number"):
            warp_by_scene_flow(image, disp, sf, K, baseline=-0.5)


@settings(max_examples=30, deadline=None)
@given(
    b=st.integers(0, 2), c=st.integers(1, 3), h=st.integers(1, 5), w=st.integers(1, 5), seed=st.integers(0, 2**16),
    sf_scale=st.sampled_from([0.0, 0.5, 5.0, 50.0]),
    special=st.sampled_from([None, float("nan"), float("inf"), -float("inf"), 1e30, 0.0, -1.0]),
)
def test_fuzz_against_reference(b, c, h, w, seed, sf_scale, special):
    image, disp, sf, K = scene(b, c, h, w, torch.float64, seed, sf_scale)
    if special is not None and b > 0:
        g = torch.Generator().manual_seed(seed)
        disp.view(-1)[torch.randint(disp.numel(), (1,), generator=g)] = special
        sf.view(-1)[torch.randint(sf.numel(), (1,), generator=g)] = special
    warped, mask = warp_by_scene_flow(image, disp, sf, K)
    ref_warped, ref_mask = reference.warp_by_scene_flow(image, disp, sf, K)
    torch.testing.assert_close(warped, ref_warped, rtol=1e-7, atol=1e-7)
    # the mask may differ where the reference's coordinates sit within rounding of the map border
    # (e.g. zero scene flow: the kernel lands exactly on the grid, the reference's K^-1 round trip
    # lands at -1e-17)
    coords, _ = reference.project_scene_flow(disp, sf, K)
    x, y = coords[:, :1], coords[:, 1:]
    near = lambda v, edge: (v - edge).abs() < 1e-6  # noqa: E731
    border = near(x, 0) | near(x, w - 1) | near(y, 0) | near(y, h - 1)
    torch.testing.assert_close(mask[~border], ref_mask[~border], rtol=0, atol=0)


@pytest.mark.parametrize("threads", [1, 2, 4])
@pytest.mark.parametrize("channels", [1, 6])
@pytest.mark.parametrize("sf_scale", [0.05, 2.0, "off_map_rows"])
@pytest.mark.parametrize("channels_last", [False, True])
def test_split_scatter_row_spans_against_reference(threads, channels, sf_scale, channels_last):
    """B = 1 < threads splits the image-gradient scatter into chunks that zero and add only the map
    rows they can touch (narrow for small scene flow, wide for large); image of another size than
    the grid; channels-last inputs; all gradients against the reference, repeatable."""
    image, disp, sf, K = scene(1, channels, 15, 22, torch.float64, seed=21,
                               sf_scale=0.05 if sf_scale == "off_map_rows" else sf_scale)
    if sf_scale == "off_map_rows":  # rows whose points all leave the map: no tap, owned gradients still written
        sf[:, 0, 5:] = 50.0
    image = torch.randn(1, channels, 13, 25, generator=torch.Generator().manual_seed(22), dtype=torch.float64)
    if channels_last:
        image, disp, sf = (t.contiguous(memory_format=torch.channels_last) for t in (image, disp, sf))
    fn = lambda i, d, s: warp_by_scene_flow(i, d, s, K)  # noqa: E731
    ref = lambda i, d, s: reference.warp_by_scene_flow(i, d, s, K)  # noqa: E731
    previous = torch.get_num_threads()
    try:
        torch.set_num_threads(threads)
        (w, m), got = grads(fn, [image, disp, sf])
        (_, _), again = grads(fn, [image, disp, sf])
    finally:
        torch.set_num_threads(previous)
    (rw, rm), expected = grads(ref, [image, disp, sf])
    torch.testing.assert_close(w, rw, **TOL[torch.float64])
    assert torch.equal(m, rm)
    for a, e in zip(got, expected):
        torch.testing.assert_close(a, e, **TOL[torch.float64])
    assert all(torch.equal(a, b) for a, b in zip(got, again))
