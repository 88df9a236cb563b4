"""raft_msf.ops.instance_norm_: instance norm + ReLU + residual add in place, the C++ kernel against the reference.

Kornia-style layout: smoke, shapes, exceptions, opcheck, values against the reference
(``raft_msf.ops.reference.instance_norm``) in float64, every ISA copy this host supports (the
``isa`` fixture of tests/conftest.py), bits on 1 and 2 threads and across the AVX2 / AVX-512 copies.

Tolerance: a normalised value is (x - mean) / std with float32 statistics summed per chunk about a
shift; against float64 it is off by a few ulp of max|n| (measured <= 1e-6 for maps of 1..4096
pixels with |mean| / std up to 100). ``TOL`` allows 2e-5 absolute on values of order 1-5;
``test_the_tolerance_rejects_a_wrong_variance`` shows that an unbiased variance (N - 1) fails it.
"""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F

from raft_msf.ops import instance_norm_, reference, reference_mode

CL = torch.channels_last
TOL = {torch.float32: dict(rtol=0, atol=2e-5), torch.float64: dict(rtol=0, atol=1e-12)}
# (B, C, H, W): one pixel, one channel, channel tails of every vector width (1, 17, 70), chunk
# tails (the kernel sums 256 pixels per chunk: 255, 257, 513 pixels), a batch of 3
SHAPES = [(1, 1, 1, 1), (1, 17, 3, 5), (2, 70, 15, 17), (1, 64, 1, 257), (3, 5, 19, 27), (1, 128, 8, 32)]
_ids = lambda s: "B{}C{}_{}x{}".format(*s)  # noqa: E731


def case(shape, dtype=torch.float32, seed=0, mean=1.0, std=3.0):
    """x ~ N(mean, std) channels-last and a residual ~ N(0, 1), contiguous."""
    g = torch.Generator().manual_seed(seed)
    x = (torch.randn(shape, generator=g, dtype=torch.float64) * std + mean).to(dtype).contiguous(memory_format=CL)
    residual = torch.randn(shape, generator=g, dtype=torch.float64).to(dtype)
    return x, residual


def run(x, residual=None, eps=1e-5, relu=False):
    y = x.clone(memory_format=CL)
    with torch.no_grad():
        out = instance_norm_(y, residual, eps, relu)
    assert out is y
    return y


class TestInstanceNormShapes:
    def test_smoke(self):
        x, residual = case((2, 8, 5, 6))
        y = run(x, residual, relu=True)
        assert y.shape == x.shape and y.dtype == x.dtype and y.is_contiguous(memory_format=CL)
        assert (y >= 0).all()

    @pytest.mark.parametrize("shape", [(0, 3, 4, 5), (2, 0, 4, 5), (2, 3, 0, 5)])
    def test_empty_is_left_alone(self, shape):
        x = torch.zeros(shape).contiguous(memory_format=CL)
        with torch.no_grad():
            instance_norm_(x, torch.zeros(shape), relu=True)
        assert x.shape == shape

    def test_the_version_is_bumped_and_the_storage_kept(self):
        x, _ = case((1, 4, 3, 3))
        ptr, version = x.data_ptr(), x._version
        with torch.no_grad():
            instance_norm_(x)
        assert x.data_ptr() == ptr and x._version > version

    def test_cuda_or_forced_reference_takes_the_reference(self):
        x, residual = case((2, 6, 4, 5))
        with reference_mode(True):
            got = run(x, residual, relu=True)
        torch.testing.assert_close(got, reference.instance_norm(x, residual, relu=True), rtol=0, atol=0)

    def test_opcheck(self):
        x, residual = case((2, 5, 3, 4))
        for args in ((x.clone(memory_format=CL), residual, 1e-5, True), (x.clone(memory_format=CL), None, 1e-3, False)):
            torch.library.opcheck(torch.ops.raft_msf.instance_norm_.default, args)


    def test_torch_compile_aot_eager(self):
        def f(x, residual):
            y = torch.nn.functional.conv2d(x, torch.ones(3, 3, 1, 1)).contiguous(memory_format=CL)
            return 2.0 * instance_norm_(y, residual, 1e-5, True)

        x, residual = case((2, 3, 5, 6))
        compiled = torch.compile(f, fullgraph=True, backend="aot_eager")
        with torch.no_grad():
            torch.testing.assert_close(compiled(x, residual), f(x, residual), rtol=0, atol=0)


class TestInstanceNormErrors:
    BAD = {
        "x 3-D": (lambda: (torch.zeros(3, 4, 5), None, 1e-5), r"x must be a 4-D \(B, C, H, W\) tensor"),
        "x int": (lambda: (torch.zeros(1, 3, 4, 5, dtype=torch.int32), None, 1e-5), "x must have dtype float32 or float64"),
        "eps 0": (lambda: (torch.zeros(1, 3, 4, 5).contiguous(memory_format=CL), None, 0.0), "eps must be a finite number > 0"),
        "eps nan": (lambda: (torch.zeros(1, 3, 4, 5).contiguous(memory_format=CL), None, float("nan")),
                    "eps must be a finite number > 0"),
        "residual shape": (lambda: (torch.zeros(1, 3, 4, 5).contiguous(memory_format=CL), torch.zeros(1, 3, 4, 4), 1e-5),
                           r"residual must have the shape of x \(1, 3, 4, 5\), got \(1, 3, 4, 4\)"),
        "residual dtype": (lambda: (torch.zeros(1, 3, 4, 5).contiguous(memory_format=CL),
                                    torch.zeros(1, 3, 4, 5, dtype=torch.float64), 1e-5),
                           "x and residual must have the same dtype"),
    }

    @pytest.mark.parametrize("forced_reference", [False, True])
    @pytest.mark.parametrize("name", list(BAD))
    def test_bad_arguments(self, name, forced_reference):
        make, message = self.BAD[name]
        with reference_mode(forced_reference), torch.no_grad(), pytest.raises(ValueError, match=message):
            instance_norm_(*make())

    @pytest.mark.parametrize("name", list(BAD))
    def test_bad_arguments_of_the_registered_op(self, name):
        make, message = self.BAD[name]
        with torch.no_grad(), pytest.raises(ValueError, match=message):
            torch.ops.raft_msf.instance_norm_(*make())

    def test_the_kernel_wants_dense_channels_last(self):
        with torch.no_grad(), pytest.raises(ValueError, match="x must be a dense channels-last tensor"):
            instance_norm_(torch.zeros(1, 3, 4, 5))
        wide = torch.zeros(1, 6, 4, 5).contiguous(memory_format=CL)
        with torch.no_grad(), pytest.raises(ValueError, match="x must be a dense channels-last tensor"):
            instance_norm_(wide[:, :3])

    @pytest.mark.parametrize("requires_grad", ["x", "residual"])
    def test_inference_only(self, requires_grad):
        x, residual = case((1, 3, 4, 5))
        x = x.requires_grad_(requires_grad == "x") * 1.0
        residual = residual.requires_grad_(requires_grad == "residual")
        with pytest.raises(RuntimeError, match="instance_norm_ is inference-only"):
            instance_norm_(x, residual)
        with pytest.raises(RuntimeError, match="instance_norm_ is inference-only"):
            torch.ops.raft_msf.instance_norm_(x, residual)  # no silent identity gradient


class TestInstanceNormValues:
    @pytest.mark.parametrize("relu", [False, True])
    @pytest.mark.parametrize("with_residual", [False, True])
    @pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
    @pytest.mark.parametrize("shape", SHAPES, ids=_ids)
    def test_against_reference(self, shape, dtype, with_residual, relu):
        x, residual = case(shape, dtype)
        residual = residual if with_residual else None
        want = reference.instance_norm(x.double(), None if residual is None else residual.double(), 1e-5, relu)
        torch.testing.assert_close(run(x, residual, relu=relu), want.to(dtype), **TOL[dtype])

    def test_the_reference_is_torch_instance_norm_relu_and_the_residual_block(self):
        x, residual = case((2, 6, 5, 7), torch.float64)
        torch.testing.assert_close(reference.instance_norm(x), F.instance_norm(x))
        torch.testing.assert_close(reference.instance_norm(x, residual, relu=True),
                                   torch.relu(residual + torch.relu(F.instance_norm(x))))

    @pytest.mark.parametrize("mean", [0.0, 100.0, -3e3])
    def test_large_means_are_summed_about_a_shift(self, mean):
        x, _ = case((1, 16, 37, 41), mean=mean, std=1.0)  # |mean| / std up to 3000
        torch.testing.assert_close(run(x), F.instance_norm(x.double()).float(), **TOL[torch.float32])

    def test_eps_and_a_constant_channel(self):
        x = torch.full((1, 2, 3, 4), 7.0).contiguous(memory_format=CL)
        x[0, 1] = torch.arange(12.0).view(3, 4)
        y = run(x, eps=0.5)
        assert torch.equal(y[0, 0], torch.zeros(3, 4))  # variance 0: (x - mean) / sqrt(eps) = 0
        torch.testing.assert_close(y[0, 1], F.instance_norm(x[:, 1:].double(), eps=0.5)[0, 0].float(), **TOL[torch.float32])

    def test_any_residual_layout_and_a_residual_aliasing_x(self):
        x, residual = case((2, 9, 6, 7))
        want = reference.instance_norm(x, residual, relu=True)
        for layout in (residual, residual.contiguous(memory_format=CL), residual.transpose(2, 3).contiguous().transpose(2, 3)):
            torch.testing.assert_close(run(x, layout, relu=True), want, **TOL[torch.float32])
        y = x.clone(memory_format=CL)
        with torch.no_grad():
            instance_norm_(y, y, relu=True)  # residual = x itself: the original x is added
        torch.testing.assert_close(y, reference.instance_norm(x, x, relu=True), **TOL[torch.float32])

    @pytest.mark.parametrize("value", [float("nan"), float("inf"), -float("inf")])
    @pytest.mark.parametrize("where", [(0, 0), (2, 3)])  # the shift pixel, another
    @pytest.mark.parametrize("relu", [False, True])
    def test_a_non_finite_value_spreads_over_its_channel_only(self, relu, where, value):
        x, residual = case((1, 3, 4, 5))
        x[0, 1, where[0], where[1]] = value
        y = run(x, residual, relu=relu)
        assert torch.isnan(y[0, 1]).all() and torch.isfinite(y[0, [0, 2]]).all()
        assert torch.isnan(reference.instance_norm(x, residual, relu=relu)[0, 1]).all()

    def test_the_tolerance_rejects_a_wrong_variance(self):
        x, _ = case((1, 8, 6, 6))
        n = x.double()[0].flatten(1)
        unbiased = ((n - n.mean(1, keepdim=True)) / n.std(1, unbiased=True, keepdim=True)).view_as(x[0])
        with pytest.raises(AssertionError):
            torch.testing.assert_close(run(x)[0], unbiased.float(), **TOL[torch.float32])


class TestInstanceNormISA:
    @pytest.mark.parametrize("shape", SHAPES, ids=_ids)
    def test_matches_reference(self, isa, shape):
        x, residual = case(shape)
        torch.testing.assert_close(run(x, residual, relu=True), reference.instance_norm(x.double(), residual.double(), relu=True).float(),
                                   **TOL[torch.float32])

    def test_the_bits_do_not_depend_on_threads_or_the_vector_width(self, num_threads):
        from raft_msf.ops import cpu_capability_scope, supported_cpu_capabilities

        x, residual = case((2, 70, 23, 29))  # channel tails, several chunks per image
        results = {}
        for name in supported_cpu_capabilities():
            for threads in (1, 2):
                torch.set_num_threads(threads)
                with cpu_capability_scope(name):
                    results[name, threads] = run(x, residual, relu=True)
        for (name, threads), got in results.items():
            assert torch.equal(got, results[name, 1]), (name, threads)
        if ("avx2", 1) in results and ("avx512", 1) in results:  # fused multiply-add in both, 8 or 16 lanes
            assert torch.equal(results["avx2", 1], results["avx512", 1])
