"""raft_msf.ops.gru_gates_ / gru_update_: the GRU's elementwise steps in place, the C++ kernels against the reference.

Values against the reference (``raft_msf.ops.reference.gru_gates`` / ``gru_update``) in float64,
every ISA copy this host supports (the ``isa`` fixture), bits on 1 and 2 threads, channel slices
for h and z, errors, inference only, opcheck. Tolerance: the float32 sigmoid is 1 / (1 + e^-x) with
a 2-ulp exp and tanh is 2 sigmoid(2x) - 1, within 3e-7 of float64 (measured); ``TOL`` allows 1e-6.
"""

from __future__ import annotations

import pytest
import torch

from raft_msf.ops import gru_gates_, gru_update_, reference, reference_mode

CL = torch.channels_last
TOL = {torch.float32: dict(rtol=0, atol=1e-6), torch.float64: dict(rtol=0, atol=1e-12)}
# (B, hidden, H, W, extra channels of x): channel tails of every vector width, one pixel, a batch of 2
SHAPES = [(1, 1, 1, 1, 0), (1, 17, 3, 5, 4), (2, 70, 6, 7, 9), (1, 128, 4, 13, 128)]
_ids = lambda s: "B{}h{}_{}x{}_x{}".format(*s)  # noqa: E731


def case(shape, dtype=torch.float32, seed=0):
    b, hd, h, w, extra = shape
    g = torch.Generator().manual_seed(seed)
    zr = (4 * torch.randn(b, 2 * hd, h, w, generator=g, dtype=torch.float64)).to(dtype).contiguous(memory_format=CL)
    x = torch.randn(b, hd + extra, h, w, generator=g, dtype=torch.float64).to(dtype).contiguous(memory_format=CL)
    q = (3 * torch.randn(b, hd, h, w, generator=g, dtype=torch.float64)).to(dtype).contiguous(memory_format=CL)
    state = torch.randn(b, hd, h, w, generator=g, dtype=torch.float64).to(dtype).contiguous(memory_format=CL)
    return zr, x, q, state


def gates(zr, x, hidden):
    zr, x = zr.clone(memory_format=CL), x.clone(memory_format=CL)
    with torch.no_grad():
        assert gru_gates_(zr, x, hidden) is zr
    return zr, x


def update(q, h, z):
    q = q.clone(memory_format=CL)
    with torch.no_grad():
        assert gru_update_(q, h, z) is q
    return q


class TestGruGatesValues:
    @pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
    @pytest.mark.parametrize("shape", SHAPES, ids=_ids)
    def test_against_reference(self, isa, shape, dtype):
        zr, x, q, state = case(shape, dtype)
        hd = shape[1]
        got_zr, got_x = gates(zr, x, hd)
        want_zr, want_x = reference.gru_gates(zr.double(), x.double(), hd)
        torch.testing.assert_close(got_zr, want_zr.to(dtype), **TOL[dtype])
        torch.testing.assert_close(got_x, want_x.to(dtype), **TOL[dtype])
        assert torch.equal(got_x[:, hd:], x[:, hd:])  # the motion part untouched
        z = got_zr[:, :hd]  # a channel slice of a channels-last map, as the GRU passes it
        want = reference.gru_update(q.double(), state.double(), z.double())
        torch.testing.assert_close(update(q, state, z), want.to(dtype), **TOL[dtype])

    def test_the_reference_is_the_grus_formulas(self):
        zr, x, q, state = case((2, 6, 3, 4, 5), torch.float64)
        gates_, gated = reference.gru_gates(zr, x, 6)
        torch.testing.assert_close(gates_, torch.sigmoid(zr))
        torch.testing.assert_close(gated, torch.cat([torch.sigmoid(zr[:, 6:]) * x[:, :6], x[:, 6:]], dim=1))
        torch.testing.assert_close(reference.gru_update(q, state, gates_[:, :6]),
                                   torch.lerp(state, torch.tanh(q), gates_[:, :6]))

    def test_forced_reference_path(self):
        zr, x, q, state = case((1, 8, 3, 4, 2))
        with reference_mode(True):
            got_zr, got_x = gates(zr, x, 8)
            got_q = update(q, state, got_zr[:, :8])
        want_zr, want_x = reference.gru_gates(zr, x, 8)
        assert torch.equal(got_zr, want_zr) and torch.equal(got_x, want_x)
        assert torch.equal(got_q, reference.gru_update(q, state, want_zr[:, :8]))

    def test_extremes_and_nan(self):
        zr, x, q, state = case((1, 16, 2, 3, 0))
        zr[0, :, 0, 0] = torch.tensor([1e4, -1e4, 88.0, -88.0, 0.0, float("nan")] + [0.0] * 26)
        q[0, :4, 0, 1] = torch.tensor([1e4, -1e4, 0.0, float("nan")])
        got_zr, _ = gates(zr, x, 16)
        assert got_zr[0, 0, 0, 0] == 1.0 and 0.0 <= got_zr[0, 1, 0, 0] < 1e-30 and torch.isnan(got_zr[0, 5, 0, 0])
        assert torch.isfinite(got_zr[0, :5, 0, 0]).all()
        z = torch.full_like(state, 1.0)
        got = update(q, state, z)  # z = 1: the new state is tanh(q)
        assert got[0, 0, 0, 1] == 1.0 and got[0, 1, 0, 1] == -1.0 and got[0, 2, 0, 1] == 0.0 and torch.isnan(got[0, 3, 0, 1])

    def test_bits_do_not_depend_on_threads(self, num_threads):
        zr, x, q, state = case((2, 70, 9, 31, 5))
        results = []
        for threads in (1, 2):
            torch.set_num_threads(threads)
            g, gx = gates(zr, x, 70)
            results.append((g, gx, update(q, state, g[:, :70])))
        assert all(torch.equal(a, b) for a, b in zip(*results))


class TestGruGatesErrors:
    def test_bad_arguments(self):
        zr, x, q, state = case((1, 4, 3, 5, 2))
        with torch.no_grad():
            with pytest.raises(ValueError, match=r"zr must have 2 \* hidden channels"):
                gru_gates_(zr, x, 3)
            with pytest.raises(ValueError, match="zr must be a 4-D"):
                gru_gates_(zr[0], x, 4)
            with pytest.raises(ValueError, match="x must have dtype float32 or float64"):
                gru_gates_(zr, x.int(), 4)
            with pytest.raises(ValueError, match="q, h and z must have the same shape"):
                gru_update_(q, state[:, :3], state)
        with torch.no_grad(), pytest.raises(ValueError, match="x must have at least hidden = 4 channels"):
            torch.ops.raft_msf.gru_gates_(zr, x[:, :3].contiguous(memory_format=CL), 4)
        with torch.no_grad(), pytest.raises(ValueError, match="zr must be a dense channels-last tensor"):
            torch.ops.raft_msf.gru_gates_(zr.contiguous(), x, 4)
        with torch.no_grad(), pytest.raises(ValueError, match="q must be a dense channels-last tensor"):
            torch.ops.raft_msf.gru_update_(q.contiguous(), state, state)
        with torch.no_grad(), pytest.raises(ValueError, match="h must be channels-last"):
            torch.ops.raft_msf.gru_update_(q, state.contiguous(), state)
        with torch.no_grad(), pytest.raises(ValueError, match="q must not share memory with h or z"):
            torch.ops.raft_msf.gru_update_(q, q, state)
        with torch.no_grad(), pytest.raises(ValueError, match="zr and x must have the same B, H, W"):
            torch.ops.raft_msf.gru_gates_(zr, x[:, :, :2].contiguous(memory_format=CL), 4)

    def test_inference_only(self):
        zr, x, q, state = case((1, 4, 3, 5, 2))
        leaf = zr.clone().requires_grad_()
        with pytest.raises(RuntimeError, match="inference-only"):
            gru_gates_(leaf * 1.0, x, 4)
        with pytest.raises(RuntimeError, match="gru_gates_ is inference-only"):
            torch.ops.raft_msf.gru_gates_((leaf * 1.0).contiguous(memory_format=CL), x, 4)
        with pytest.raises(RuntimeError, match="gru_update_ is inference-only"):
            torch.ops.raft_msf.gru_update_(q, state.requires_grad_(), state)

    def test_opcheck(self):
        zr, x, q, state = case((2, 5, 3, 4, 3))
        torch.library.opcheck(torch.ops.raft_msf.gru_gates_.default, (zr.clone(memory_format=CL), x.clone(memory_format=CL), 5))
        torch.library.opcheck(torch.ops.raft_msf.gru_update_.default, (q.clone(memory_format=CL), state, torch.sigmoid(state)))
