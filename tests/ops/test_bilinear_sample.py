"""raft_msf.ops.bilinear_sample: C++ kernel against the reference, gradients, determinism, errors."""

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from raft_msf.ops import bilinear_sample, reference, reference_mode

DTYPES = [torch.float32, torch.float64]
TOL = {torch.float32: dict(rtol=1e-5, atol=1e-5), torch.float64: dict(rtol=1e-12, atol=1e-12)}
SPECIALS = [float("nan"), float("inf"), -float("inf"), 1e30, -1e30, -1.0, -2.0, -2.5]


def make_coords(b, ho, wo, h, w, dtype, seed=0, margin=3.0, fractional=False):
    """Points over [-margin, W-1+margin] x [-margin, H-1+margin]; fractional: >= 0.1 px off integers."""
    g = torch.Generator().manual_seed(seed)
    lo = torch.tensor([-margin, -margin], dtype=dtype).view(1, 2, 1, 1)
    span = torch.tensor([w - 1 + 2 * margin, h - 1 + 2 * margin], dtype=dtype).view(1, 2, 1, 1)
    coords = lo + span * torch.rand(b, 2, ho, wo, generator=g, dtype=dtype)
    if fractional:
        coords = coords.floor() + 0.1 + 0.8 * torch.rand(b, 2, ho, wo, generator=g, dtype=dtype)
    return coords


def make_image(b, c, h, w, dtype, seed=0):
    return torch.randn(b, c, h, w, generator=torch.Generator().manual_seed(seed + 100), dtype=dtype)


def grads(fn, inputs, seed=1):
    inputs = [t.detach().clone().requires_grad_(True) for t in inputs]
    samples, mask = fn(*inputs)
    g = torch.randn(samples.shape, generator=torch.Generator().manual_seed(seed), dtype=samples.dtype)
    return (samples, mask), torch.autograd.grad((samples * g).sum(), inputs)


class TestBilinearSample:
    @pytest.mark.parametrize("dtype", DTYPES)
    @pytest.mark.parametrize("shape", [(2, 3, 5, 7, 4, 6), (1, 1, 1, 1, 3, 3), (2, 2, 1, 9, 2, 5), (1, 4, 8, 1, 5, 1),
                                       (3, 5, 6, 6, 6, 6)])
    def test_values(self, dtype, shape):
        b, c, h, w, ho, wo = shape
        image = make_image(b, c, h, w, dtype, seed=sum(shape))
        coords = make_coords(b, ho, wo, h, w, dtype, seed=sum(shape))
        coords[:, :, 0, 0] = torch.tensor([0.0, 0.0], dtype=dtype)  # integer points and the map corners
        coords[:, :, -1, -1] = torch.tensor([w - 1.0, h - 1.0], dtype=dtype)
        samples, mask = bilinear_sample(image, coords)
        ref_samples, ref_mask = reference.bilinear_sample(image, coords)
        assert samples.shape == (b, c, ho, wo) and mask.shape == (b, 1, ho, wo) and mask.dtype == dtype
        torch.testing.assert_close(samples, ref_samples, **TOL[dtype])
        torch.testing.assert_close(mask, ref_mask, rtol=0, atol=0)
        assert mask[:, :, 0, 0].eq(1).all() and mask[:, :, -1, -1].eq(1).all()

    @pytest.mark.parametrize("dtype", DTYPES)
    @pytest.mark.parametrize("fractional", [False, True])
    def test_backward(self, dtype, fractional):
        image = make_image(2, 3, 6, 7, dtype)
        coords = make_coords(2, 5, 8, 6, 7, dtype, seed=2, fractional=fractional)
        (_, _), (gi, gc) = grads(bilinear_sample, [image, coords])
        (_, _), (rgi, rgc) = grads(reference.bilinear_sample, [image, coords])
        torch.testing.assert_close(gi, rgi, **TOL[dtype])
        torch.testing.assert_close(gc, rgc, **TOL[dtype])

    @pytest.mark.parametrize("which", [0, 1])
    def test_gradient_of_one_input_only(self, which):
        image = make_image(2, 3, 4, 5, torch.float64)
        coords = make_coords(2, 3, 3, 4, 5, torch.float64, seed=3)
        inputs = [image.clone(), coords.clone()]
        inputs[which].requires_grad_(True)
        (g,) = torch.autograd.grad(bilinear_sample(*inputs)[0].square().sum(), [inputs[which]])
        ref_inputs = [image.clone(), coords.clone()]
        ref_inputs[which].requires_grad_(True)
        (rg,) = torch.autograd.grad(reference.bilinear_sample(*ref_inputs)[0].square().sum(), [ref_inputs[which]])
        torch.testing.assert_close(g, rg, **TOL[torch.float64])

    @pytest.mark.parametrize("dtype", DTYPES)
    def test_non_contiguous(self, dtype):
        image = make_image(2, 3, 6, 7, dtype).permute(0, 2, 3, 1).contiguous().permute(0, 3, 1, 2)
        coords = make_coords(2, 4, 5, 6, 7, dtype).transpose(2, 3).contiguous().transpose(2, 3)
        assert not image.is_contiguous() and not coords.is_contiguous()
        (s, m), (gi, gc) = grads(bilinear_sample, [image, coords])
        (rs, rm), (rgi, rgc) = grads(reference.bilinear_sample, [image, coords])
        torch.testing.assert_close(s, rs, **TOL[dtype])
        torch.testing.assert_close(gi, rgi, **TOL[dtype])
        torch.testing.assert_close(gc, rgc, **TOL[dtype])

    @pytest.mark.parametrize("dtype", DTYPES)
    def test_far_and_non_finite_coords(self, dtype):
        image = make_image(2, 2, 3, 4, dtype)
        coords = make_coords(2, 3, len(SPECIALS), 3, 4, dtype)
        for i, v in enumerate(SPECIALS):
            coords[0, 0, :, i] = v  # x special
            coords[1, :, :, i] = v  # x and y special
        coords[0, 1, 1, :] = float("nan")
        (s, m), (gi, gc) = grads(bilinear_sample, [image, coords])
        (rs, rm), (rgi, rgc) = grads(reference.bilinear_sample, [image, coords])
        assert torch.isfinite(s).all() and torch.isfinite(gi).all() and torch.isfinite(gc).all()
        torch.testing.assert_close(s, rs, **TOL[dtype])
        torch.testing.assert_close(m, rm, rtol=0, atol=0)
        torch.testing.assert_close(gi, rgi, **TOL[dtype])
        torch.testing.assert_close(gc, rgc, **TOL[dtype])

    def test_hand_computed(self):
        image = torch.arange(12.0).view(1, 1, 3, 4)  # value = 4 y + x
        pts = [(1.0, 2.0, 9.0, 1.0), (0.5, 0.0, 0.5, 1.0), (2.25, 1.5, 8.25, 1.0), (3.0, 2.0, 11.0, 1.0),
               (3.5, 0.0, 1.5, 0.0), (-0.5, 1.0, 2.0, 0.0), (-1.0, 1.0, 0.0, 0.0), (4.0, 0.0, 0.0, 0.0)]
        coords = torch.tensor([[p[0], p[1]] for p in pts]).t().reshape(1, 2, 1, len(pts))
        samples, mask = bilinear_sample(image, coords)
        assert samples.flatten().tolist() == [p[2] for p in pts]
        assert mask.flatten().tolist() == [p[3] for p in pts]

    @pytest.mark.parametrize("seed", [0, 1, 2])
    def test_gradcheck(self, seed):
        image = make_image(2, 2, 4, 5, torch.float64, seed=seed).requires_grad_(True)
        coords = make_coords(2, 3, 4, 4, 5, torch.float64, seed=seed, margin=1.5, fractional=True)
        assert torch.autograd.gradcheck(bilinear_sample, (image, coords.requires_grad_(True)))

    @pytest.mark.parametrize("dtype", DTYPES)
    def test_empty(self, dtype):
        image = make_image(0, 3, 4, 5, dtype).requires_grad_(True)
        coords = make_coords(0, 2, 2, 4, 5, dtype).requires_grad_(True)
        samples, mask = bilinear_sample(image, coords)
        assert samples.shape == (0, 3, 2, 2) and mask.shape == (0, 1, 2, 2)
        samples.sum().backward()
        assert image.grad.shape == image.shape and coords.grad.shape == coords.shape
        image = make_image(1, 3, 4, 5, dtype).requires_grad_(True)
        samples, mask = bilinear_sample(image, make_coords(1, 0, 3, 4, 5, dtype))
        assert samples.shape == (1, 3, 0, 3)
        samples.sum().backward()
        assert image.grad.eq(0).all()

    @pytest.mark.parametrize("batch", [1, 2, 3])
    def test_deterministic_image_gradient(self, batch):
        image = make_image(batch, 3, 20, 24, torch.float32)
        coords = make_coords(batch, 40, 48, 20, 24, torch.float32, seed=5)  # many points hit each pixel
        (_, _), (gi, gc) = grads(bilinear_sample, [image, coords])
        for _ in range(3):
            (_, _), (gi2, gc2) = grads(bilinear_sample, [image, coords])
            assert torch.equal(gi, gi2) and torch.equal(gc, gc2)
        previous = torch.get_num_threads()
        try:
            torch.set_num_threads(1)
            (_, _), (gi1, gc1) = grads(bilinear_sample, [image, coords])
        finally:
            torch.set_num_threads(previous)
        torch.testing.assert_close(gi1, gi, rtol=1e-5, atol=1e-5)
        assert torch.equal(gc1, gc)  # owned per output pixel: independent of the thread count
        if batch >= previous:  # one chunk per batch element: independent of the thread count
            assert torch.equal(gi1, gi)

    def test_double_backward_raises(self):
        image = make_image(1, 1, 3, 3, torch.float64).requires_grad_(True)
        coords = make_coords(1, 2, 2, 3, 3, torch.float64, fractional=True).requires_grad_(True)
        (g,) = torch.autograd.grad(bilinear_sample(image, coords)[0].sum(), [coords], create_graph=True)
        with pytest.raises(RuntimeError, match="double backward .* is not supported"):
            g.sum().backward()

    @pytest.mark.parametrize("requires_grad", [False, True])
    @pytest.mark.parametrize("dtype", DTYPES)
    def test_opcheck(self, requires_grad, dtype):
        image = make_image(2, 3, 4, 5, dtype).requires_grad_(requires_grad)
        coords = make_coords(2, 3, 2, 4, 5, dtype, fractional=True).requires_grad_(requires_grad)
        torch.library.opcheck(torch.ops.raft_msf.bilinear_sample.default, (image, coords))

    @pytest.mark.parametrize("flags", [(True, True), (True, False), (False, True)])
    def test_opcheck_backward_op(self, flags):
        image = make_image(2, 3, 4, 5, torch.float64)
        coords = make_coords(2, 3, 2, 4, 5, torch.float64)
        grad = torch.randn(2, 3, 3, 2, dtype=torch.float64)
        torch.library.opcheck(torch.ops.raft_msf._bilinear_sample_backward.default,
                              (grad, image if flags[1] else None, coords, 4, 5, *flags))


BAD_CASES = [
    (lambda i, c: (i[0], c), "image must be a 4-D (B, C, H, W) tensor, got 3-D"),
    (lambda i, c: (i, c[0]), "coords must be a 4-D (B, 2, Ho, Wo) tensor, got 3-D"),
    (lambda i, c: (i, c[:, :1]), "coords must have channels (dim 1, x then y) = 2, got 1"),
    (lambda i, c: (i, c[:1]), "image and coords must have the same batch size, got 2 and 1"),
    (lambda i, c: (i, c.double()), "image and coords must have the same dtype"),
    (lambda i, c: (i.int(), c), "image must be float32 or float64, got"),
]


class TestBilinearSampleErrors:
    @pytest.mark.parametrize("forced_reference", [False, True])
    @pytest.mark.parametrize("make, message", BAD_CASES)
    def test_bad_arguments(self, make, message, forced_reference):
        image, coords = make_image(2, 3, 4, 5, torch.float32), make_coords(2, 3, 3, 4, 5, torch.float32)
        with reference_mode(forced_reference):
            with pytest.raises(RuntimeError) as info:
                bilinear_sample(*make(image, coords))
        assert message in str(info.value)


@settings(max_examples=40, deadline=None)
@given(
    b=st.integers(0, 2), c=st.integers(1, 3), h=st.integers(1, 5), w=st.integers(1, 5),
    ho=st.integers(1, 4), wo=st.integers(1, 4), seed=st.integers(0, 2**16),
    special=st.sampled_from([None] + SPECIALS), double=st.booleans(),
)
def test_fuzz_against_reference(b, c, h, w, ho, wo, seed, special, double):
    dtype = torch.float64 if double else torch.float32
    image = make_image(b, c, h, w, dtype, seed)
    coords = make_coords(b, ho, wo, h, w, dtype, seed, margin=4.0)
    if special is not None and b > 0:
        idx = torch.randint(coords.numel(), (2,), generator=torch.Generator().manual_seed(seed))
        coords.view(-1)[idx] = special
    (s, m), (gi, gc) = grads(bilinear_sample, [image, coords], seed)
    (rs, rm), (rgi, rgc) = grads(reference.bilinear_sample, [image, coords], seed)
    for a, r in ((s, rs), (m, rm), (gi, rgi), (gc, rgc)):
        torch.testing.assert_close(a, r, **TOL[dtype])


def _with_threads(n, fn):
    previous = torch.get_num_threads()
    try:
        torch.set_num_threads(n)
        return fn()
    finally:
        torch.set_num_threads(previous)


@pytest.mark.parametrize("threads", [1, 2, 4])
@pytest.mark.parametrize("channels", [1, 6])
@pytest.mark.parametrize("spread", ["local", "far", "special", "nan_rows"])
@pytest.mark.parametrize("channels_last", [False, True])
def test_split_scatter_row_spans_against_reference(threads, channels, spread, channels_last):
    """B < threads splits the image-gradient scatter into chunks that zero and add only the rows they
    can touch: points near their own row (narrow spans), all over the map (wide spans), and NaN / Inf /
    huge points (no rows or clamped ones); channels-last inputs take the same path."""
    b, h, w = 1, 17, 23
    image = make_image(b, channels, h, w, torch.float64, seed=7)
    g = torch.Generator().manual_seed(8)
    grid_y, grid_x = torch.meshgrid(torch.arange(h, dtype=torch.float64), torch.arange(w, dtype=torch.float64),
                                    indexing="ij")
    coords = torch.stack([grid_x, grid_y]).unsqueeze(0) + 1.5 * torch.randn(b, 2, h, w, generator=g, dtype=torch.float64)
    if spread == "far":
        coords = make_coords(b, h, w, h, w, torch.float64, seed=9)
    elif spread == "special":
        flat = coords.view(-1)
        idx = torch.randperm(flat.numel(), generator=g)[: flat.numel() // 4]
        flat[idx] = torch.tensor(SPECIALS, dtype=torch.float64).repeat(idx.numel() // len(SPECIALS) + 1)[: idx.numel()]
    elif spread == "nan_rows":  # a chunk whose points touch no row must still write its coords gradient
        coords[:, 1, h // 3:] = float("nan")
    if channels_last:
        image = image.contiguous(memory_format=torch.channels_last)
        coords = coords.contiguous(memory_format=torch.channels_last)
    (s, m), (gi, gc) = _with_threads(threads, lambda: grads(bilinear_sample, [image, coords]))
    (rs, rm), (rgi, rgc) = grads(reference.bilinear_sample, [image, coords])
    torch.testing.assert_close(s, rs, **TOL[torch.float64])
    assert torch.equal(m, rm)
    torch.testing.assert_close(gi, rgi, **TOL[torch.float64])
    torch.testing.assert_close(gc, rgc, **TOL[torch.float64])
    (_, _), (gi2, gc2) = _with_threads(threads, lambda: grads(bilinear_sample, [image, coords]))
    assert torch.equal(gi, gi2) and torch.equal(gc, gc2)
