"""Convolutions with oneDNN-packed weights (raft_msf.model.packed); the snapshot that uses them: test_frozen.py."""

import copy
import io

import pytest
import torch
from torch import nn
from torch.nn import functional as F

from raft_msf.model import packed as packed_module
from raft_msf.model.packed import PackedConv2d, pack_convolutions, packing_available
from tests.model._onednn import run_verbose, weight_reorders

pytestmark = pytest.mark.skipif(not packing_available(), reason="this torch build has no oneDNN packing ops")

CONVS = [
    dict(in_channels=8, out_channels=16, kernel_size=3, padding=1),
    dict(in_channels=8, out_channels=12, kernel_size=(1, 5), padding=(0, 2), bias=False),
    dict(in_channels=8, out_channels=8, kernel_size=(5, 1), padding=(2, 0), stride=2),
    dict(in_channels=8, out_channels=16, kernel_size=7, padding=3, stride=2),
    dict(in_channels=8, out_channels=8, kernel_size=3, padding=2, dilation=2, groups=4),
    dict(in_channels=6, out_channels=576, kernel_size=1),
]


@pytest.mark.parametrize("kwargs", CONVS)
@pytest.mark.parametrize("channels_last", [False, True])
def test_packed_conv_matches_conv2d(kwargs, channels_last):
    torch.manual_seed(0)
    conv = nn.Conv2d(**kwargs)
    packed = PackedConv2d(conv)
    x = torch.randn(2, kwargs["in_channels"], 13, 22)
    if channels_last:
        x = x.contiguous(memory_format=torch.channels_last)
    with torch.no_grad():
        want, got = conv(x), packed(x)
    assert got.shape == want.shape and got.dtype == torch.float32
    assert got.is_contiguous(memory_format=torch.channels_last)
    torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-5)


def test_packed_conv_keeps_the_dense_weights():
    conv = nn.Conv2d(4, 6, 3, padding=1)
    packed = PackedConv2d(conv)
    assert set(packed.state_dict()) == {"weight", "bias"}
    torch.testing.assert_close(packed.weight, conv.weight)
    assert packed.weight.data_ptr() != conv.weight.data_ptr() and not packed.weight.requires_grad
    assert packed.padding == conv.padding and packed.stride == conv.stride


def test_packed_conv_load_state_dict_repacks():
    torch.manual_seed(0)
    packed = PackedConv2d(nn.Conv2d(4, 6, 3, padding=1))
    other = nn.Conv2d(4, 6, 3, padding=1)
    packed.load_state_dict(other.state_dict())
    x = torch.randn(1, 4, 9, 9)
    with torch.no_grad():
        torch.testing.assert_close(packed(x), other(x), rtol=1e-5, atol=1e-5)


def test_packed_conv_other_dtype_takes_the_dense_weight():
    conv = nn.Conv2d(4, 6, 3, padding=1).double()
    packed = PackedConv2d(nn.Conv2d(4, 6, 3, padding=1))
    packed.load_state_dict({k: v.float() for k, v in conv.state_dict().items()})
    x = torch.randn(1, 4, 8, 8, dtype=torch.float64)
    with torch.no_grad():
        torch.testing.assert_close(packed(x), conv(x), rtol=1e-6, atol=1e-6)


def test_packed_conv_errors():
    with pytest.raises(ValueError, match="conv must be a float32 CPU nn.Conv2d"):
        PackedConv2d(nn.Conv2d(4, 4, 3, padding=1, padding_mode="replicate"))
    with pytest.raises(ValueError, match="conv must be a float32 CPU nn.Conv2d"):
        PackedConv2d(nn.Conv2d(4, 4, 3, padding="same"))
    with pytest.raises(ValueError, match="conv must be a float32 CPU nn.Conv2d"):
        PackedConv2d(nn.Conv2d(4, 4, 3).double())
    packed = PackedConv2d(nn.Conv2d(4, 6, 3))
    with pytest.raises(ValueError, match=r"x must be \(B, 4, H, W\), got \(1, 5, 8, 8\)"):
        packed(torch.randn(1, 5, 8, 8))
    with pytest.raises(ValueError, match=r"x must be \(B, 4, H, W\), got \(4, 8, 8\)"):
        packed(torch.randn(4, 8, 8))
    with pytest.raises(RuntimeError, match="inference-only"):
        packed(torch.randn(1, 4, 8, 8, requires_grad=True))


def test_packed_conv_copies_and_pickles():
    conv = nn.Conv2d(4, 6, 3, padding=1)
    packed = PackedConv2d(conv)
    buf = io.BytesIO()
    torch.save(packed, buf)
    buf.seek(0)
    x = torch.randn(1, 4, 9, 9)
    with torch.no_grad():
        want = conv(x)
        for other in (copy.deepcopy(packed), torch.load(buf, weights_only=False)):
            torch.testing.assert_close(other(x), want, rtol=1e-5, atol=1e-5)


def test_pack_convolutions_replaces_only_packable_convs_of_a_copy():
    torch.manual_seed(0)
    net = nn.Sequential(nn.Conv2d(3, 8, 3, padding=1), nn.ReLU(),
                        nn.Sequential(nn.Conv2d(8, 8, 3, padding=1, padding_mode="replicate"), nn.Conv2d(8, 4, 1)))
    packed = pack_convolutions(net)
    kinds = [type(m).__name__ for m in packed.modules() if "Conv" in type(m).__name__]
    assert kinds == ["PackedConv2d", "Conv2d", "PackedConv2d"]
    assert [type(m).__name__ for m in net.modules() if "Conv" in type(m).__name__] == ["Conv2d"] * 3
    x = torch.randn(2, 3, 10, 12)
    with torch.no_grad():
        torch.testing.assert_close(packed(x), net(x), rtol=1e-5, atol=1e-5)


def test_packed_conv_with_onednn_disabled_takes_the_dense_weight(monkeypatch):
    conv = nn.Conv2d(4, 6, 3, padding=1)
    packed = PackedConv2d(conv)
    calls = []
    monkeypatch.setattr(torch.nn.functional, "conv2d", lambda *a: calls.append(a) or torch.conv2d(*a))
    monkeypatch.setattr(torch.backends.mkldnn, "enabled", False)
    x = torch.randn(1, 4, 9, 9)
    with torch.no_grad():
        got = packed(x)
    assert len(calls) == 1
    torch.testing.assert_close(got, conv(x).detach(), rtol=1e-5, atol=1e-5)


def test_packing_turns_off_when_the_private_ops_fail(monkeypatch):
    class BrokenOps:  # e.g. a torch version whose private signature differs
        def _reorder_convolution_weight(self, *args):
            raise TypeError("unexpected arguments")

        def _convolution_pointwise(self, *args):
            raise TypeError("unexpected arguments")

    monkeypatch.setattr(packed_module, "_ops", BrokenOps)
    packed_module._packing_works.cache_clear()
    try:
        assert not packing_available()
        net = nn.Sequential(nn.Conv2d(3, 8, 3, padding=1))
        assert type(pack_convolutions(net)[0]) is nn.Conv2d
    finally:
        monkeypatch.undo()
        packed_module._packing_works.cache_clear()
    assert packing_available()


def test_pack_convolutions_without_onednn_copies_as_is(monkeypatch):
    net = nn.Sequential(nn.Conv2d(3, 8, 3, padding=1))
    monkeypatch.setattr(torch.backends.mkldnn, "enabled", False)
    assert not packing_available()
    packed = pack_convolutions(net)
    assert type(packed[0]) is nn.Conv2d and packed[0] is not net[0]


@pytest.mark.parametrize("context_dim", [0, 5])
def test_a_packed_gru_packs_its_stacked_weights_and_runs_channels_last(context_dim):
    from raft_msf.model.update import SepConvGRU

    torch.manual_seed(0)
    gru = SepConvGRU(hidden_dim=8, input_dim=context_dim + 6, context_dim=context_dim).eval()
    fast = pack_convolutions(gru)
    h, motion = torch.randn(2, 8, 7, 9), torch.randn(2, 6, 7, 9)
    context = torch.randn(2, context_dim, 7, 9)
    with torch.no_grad():
        prepared = fast.prepare(context)
        assert all(getattr(p, w).is_mkldnn for p in prepared for w in ("weight_zr", "weight_q"))
        assert not gru.prepare(context).horizontal.weight_zr.is_mkldnn
        want, got = gru.step(h, motion, gru.prepare(context)), fast.step(h, motion, prepared)
    assert got.is_contiguous(memory_format=torch.channels_last)
    torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-5)


def test_a_packed_gru_packs_its_weights_for_the_images_x(monkeypatch):
    # prepare() knows the shape of x = [h, motion] from the context: each weight is packed for it
    # (on the AMD EPYC Zen 5 oneDNN's default blocking happened to be the one it picks for these)
    from raft_msf.model import update as update_module

    calls = []
    real = update_module.pack_weight
    monkeypatch.setattr(update_module, "pack_weight", lambda w, padding, size=None: calls.append(
        (tuple(w.shape), tuple(size))) or real(w, padding, size))
    gru = pack_convolutions(update_module.SepConvGRU(hidden_dim=8, input_dim=5 + 6, context_dim=5).eval())
    with torch.no_grad():
        gru.prepare(torch.randn(3, 5, 7, 9))
    assert calls == [((16, 14, 1, 5), (3, 14, 7, 9)), ((8, 14, 1, 5), (3, 14, 7, 9)),
                     ((16, 14, 5, 1), (3, 14, 7, 9)), ((8, 14, 5, 1), (3, 14, 7, 9))]


def test_a_packed_motion_encoder_returns_one_channels_last_map():
    from raft_msf.model.update import MotionEncoder

    torch.manual_seed(0)
    encoder = MotionEncoder(18, (16, 12), (8, 4), 16).eval()
    fast = pack_convolutions(encoder)
    corr, flow, disp, sf = torch.randn(2, 18, 7, 9), torch.randn(2, 2, 7, 9), torch.randn(2, 1, 7, 9), torch.randn(2, 3, 7, 9)
    with torch.no_grad():
        want, got = encoder(corr, flow, disp, sf), fast(corr, flow, disp, sf)
    assert not want.is_contiguous(memory_format=torch.channels_last) and want.is_contiguous()
    assert got.is_contiguous(memory_format=torch.channels_last)
    torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-5)
    assert torch.equal(got[:, -6:], torch.cat([flow, disp, sf], dim=1))


@pytest.mark.parametrize("activation", [nn.ReLU(), nn.ReLU(inplace=True), nn.LeakyReLU(0.1), nn.LeakyReLU(0.3)])
@pytest.mark.parametrize("kwargs", CONVS[:4])
def test_packed_conv_with_a_post_op_equals_the_conv_then_the_activation(kwargs, activation):
    torch.manual_seed(0)
    conv = nn.Conv2d(**kwargs)
    packed = PackedConv2d(conv, activation)
    x = torch.randn(2, kwargs["in_channels"], 13, 22).contiguous(memory_format=torch.channels_last)
    with torch.no_grad():
        plain = PackedConv2d(conv)(x)
        want, got = activation(plain.clone()), packed(x)
    assert (got < 0).any() == isinstance(activation, nn.LeakyReLU)
    assert torch.equal(got, want)  # oneDNN's post-op: the same max / slope on the same sums
    assert f"post_op={packed.post_op}" in repr(packed)
    with torch.no_grad():  # the dense fallback applies the activation too
        dense = packed(x.double())
    torch.testing.assert_close(dense, activation(conv.double()(x.double())), rtol=1e-6, atol=1e-6)


def test_packed_conv_refuses_other_activations():
    with pytest.raises(ValueError, match="activation must be None, nn.ReLU or nn.LeakyReLU, got GELU"):
        PackedConv2d(nn.Conv2d(4, 4, 3), nn.GELU())


def test_pack_convolutions_fuses_a_following_activation_of_a_sequential():
    torch.manual_seed(0)

    class Shifted(nn.ReLU):  # a subclass may change forward: not fused
        def forward(self, x):
            return super().forward(x - 1.0)

    net = nn.Sequential(nn.Conv2d(3, 8, 3, padding=1), nn.ReLU(inplace=True), nn.Conv2d(8, 8, 3, padding=1),
                        nn.LeakyReLU(0.1), nn.Conv2d(8, 8, 1), Shifted(), nn.ReLU(), nn.Conv2d(8, 4, 1))
    packed = pack_convolutions(net)
    assert [type(m).__name__ for m in packed] == ["PackedConv2d", "Identity", "PackedConv2d", "Identity",
                                                   "PackedConv2d", "Shifted", "ReLU", "PackedConv2d"]
    assert [m.post_op for m in packed if isinstance(m, PackedConv2d)] == ["relu", "leaky_relu", "none", "none"]
    assert type(net[1]) is nn.ReLU  # the original is not touched
    x = torch.randn(2, 3, 10, 12)
    with torch.no_grad():
        torch.testing.assert_close(packed(x), net(x), rtol=1e-5, atol=1e-5)


def test_packed_conv2d_adds_a_map_as_onednn_post_op_with_the_bits_of_add():
    from raft_msf.model.packed import _binary_add_works, pack_weight, packed_conv2d

    torch.manual_seed(0)
    w = torch.randn(12, 8, 1, 5)
    x = torch.randn(2, 8, 7, 9).contiguous(memory_format=torch.channels_last)
    packed = pack_weight(w, [0, 2])
    plain = packed_conv2d(x, packed, [0, 2])
    assert _binary_add_works()
    for add in (torch.randn(2, 12, 7, 9).contiguous(memory_format=torch.channels_last),  # the post-op
                torch.randn(2, 12, 7, 9),  # contiguous: add_
                torch.randn(1, 12, 1, 1)):  # a broadcast bias: add_
        got = packed_conv2d(x, packed, [0, 2], add)
        assert torch.equal(got, plain + add) and got.is_contiguous(memory_format=torch.channels_last)
        torch.testing.assert_close(got, F.conv2d(x, w, padding=(0, 2)) + add, rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("activation", [None, nn.ReLU(), nn.LeakyReLU(0.1)])
@pytest.mark.parametrize("bias", [True, False])
def test_padded_outputs_are_zero_channels_after_the_convolutions(activation, bias):
    torch.manual_seed(0)
    conv = nn.Conv2d(8, 10, 3, padding=1, bias=bias)
    x = torch.randn(2, 8, 7, 9).contiguous(memory_format=torch.channels_last)
    padded = PackedConv2d(conv, activation, pad_outputs=6)
    with torch.no_grad():
        want, got, dense = PackedConv2d(conv, activation)(x), padded(x), padded(x.double())
    assert got.shape == (2, 16, 7, 9) and got.is_contiguous(memory_format=torch.channels_last)
    torch.testing.assert_close(got[:, :10], want, rtol=1e-6, atol=1e-6)  # another width, maybe other blocking
    assert torch.equal(got[:, 10:], torch.zeros(2, 6, 7, 9)) and torch.equal(dense[:, 10:], torch.zeros_like(dense[:, 10:]))
    assert "pad_outputs=6" in repr(padded) and set(padded.state_dict()) == ({"weight", "bias"} if bias else {"weight"})
    with pytest.raises(ValueError, match="pad_outputs must be an integer >= 0, got -1"):
        PackedConv2d(conv, pad_outputs=-1)


def test_pack_update_block_writes_the_states_into_the_motion_convs_padding():
    from raft_msf.model.update import STATE_CHANNELS, UpdateBlock, pack_update_block

    torch.manual_seed(0)
    block = UpdateBlock(18, hidden_dim=8, context_dim=5, motion_corr_dims=(16, 12), motion_state_dims=(8, 4),
                        motion_dim=16, head_dims=(8, 4), mask_dim=8, upsample_factor=2).eval()
    fast = pack_update_block(block)
    assert fast.encoder.conv.pad_outputs == STATE_CHANNELS and type(fast.encoder.relu) is nn.Identity
    assert type(block.encoder.conv) is nn.Conv2d and type(block.encoder.relu) is nn.ReLU  # the original kept
    corr, flow, disp, sf = torch.randn(2, 18, 7, 9), torch.randn(2, 2, 7, 9), torch.randn(2, 1, 7, 9), torch.randn(2, 3, 7, 9)
    with torch.no_grad():
        want, got = block.encoder(corr, flow, disp, sf), fast.encoder(corr, flow, disp, sf)
    assert got.shape == want.shape == (2, 16, 7, 9) and got.is_contiguous(memory_format=torch.channels_last)
    torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-5)
    assert torch.equal(got[:, -STATE_CHANNELS:], torch.cat([flow, disp, sf], dim=1))


def test_a_packed_conv_pickled_before_post_ops_loads():
    packed = PackedConv2d(nn.Conv2d(4, 6, 3, padding=1))
    state = packed.__getstate__()
    for name in ("post_op", "post_op_scalars", "pad_outputs", "input_size"):
        del state[name]
    old = PackedConv2d.__new__(PackedConv2d)
    old.__setstate__(state)
    x = torch.randn(1, 4, 9, 9)
    with torch.no_grad():
        assert old.post_op == "none" and old.pad_outputs == 0 and old.input_size is None
        assert torch.equal(old(x), packed(x))


# The release's motion-encoder convolution at an 8x8 grid (a 64x64 image): packed without a shape,
# oneDNN reordered its weight on every call (6.5 ms against a 0.09 ms convolution, AMD EPYC Zen 5);
# and two 1/8-resolution ones of a 256x832 image whose default blocking is not the one picked.
SHAPED = [((1, 256, 8, 8), dict(in_channels=256, out_channels=192, kernel_size=3, padding=1)),
          ((1, 324, 32, 104), dict(in_channels=324, out_channels=256, kernel_size=1)),
          ((2, 96, 9, 20), dict(in_channels=96, out_channels=40, kernel_size=(5, 1), padding=(2, 0)))]


@pytest.mark.parametrize("shape,kwargs", SHAPED)
def test_input_size_packs_the_weight_as_the_convolution_takes_it(capfd, shape, kwargs):
    torch.manual_seed(0)
    conv = nn.Conv2d(**kwargs)
    x = torch.randn(shape).contiguous(memory_format=torch.channels_last)
    sized, default = PackedConv2d(conv, input_size=shape), PackedConv2d(conv)
    assert sized.input_size == shape and f"input_size={shape}" in repr(sized)
    with torch.no_grad():
        default(x)  # oneDNN's primitive is made once; the verbose calls below run it
        sized(x)
    got, log = run_verbose(capfd, lambda: sized(x))
    assert weight_reorders(log) == [], "the weight packed for its input shape is reordered again"
    with torch.no_grad():
        assert torch.equal(got, default(x))  # the same convolution: the same bits
        torch.testing.assert_close(got, conv(x), rtol=1e-5, atol=1e-5)


def test_pack_weight_packs_for_its_input_size(capfd):
    torch.manual_seed(0)
    shape, kwargs = SHAPED[0]
    weight = torch.randn(kwargs["out_channels"], kwargs["in_channels"], 3, 3)
    x = torch.randn(shape).contiguous(memory_format=torch.channels_last)
    sized, default = packed_module.pack_weight(weight, [1, 1], shape), packed_module.pack_weight(weight, [1, 1])
    with torch.no_grad():
        want = packed_module.packed_conv2d(x, default, [1, 1])
        packed_module.packed_conv2d(x, sized, [1, 1])
    got, log = run_verbose(capfd, lambda: packed_module.packed_conv2d(x, sized, [1, 1]))
    assert weight_reorders(log) == []
    assert torch.equal(got, want)


def test_pack_update_block_packs_every_convolution_for_the_grid():
    from raft_msf.model.update import UpdateBlock, pack_update_block

    block = UpdateBlock(corr_channels=2 * 9, hidden_dim=8, context_dim=4, motion_corr_dims=(8, 8),
                        motion_state_dims=(4, 4), motion_dim=12, head_dims=(4, 4), mask_dim=8).eval()
    packed = pack_update_block(block, (2, 5, 7))
    convs = [m for m in packed.modules() if isinstance(m, PackedConv2d)]
    assert packed.encoder.conv.pad_outputs and packed.encoder.conv.input_size == (2, 8 + 3 * 4, 5, 7)
    assert all(m.input_size == (2, m.in_channels, 5, 7) for m in convs)
    assert type(packed.gru).__name__ == "PackedSepConvGRU" and type(pack_update_block(block).gru).__name__ == "SepConvGRU"


def test_input_size_errors():
    conv = nn.Conv2d(4, 6, 3, padding=1)
    for bad in [(1, 5, 8, 8), (1, 4, 8), (0, 4, 8, 8), (1, 4, 8.0, 8), (1, 4, True, 8), 8, "1488"]:
        with pytest.raises(ValueError, match=r"input_size must be \(B, 4, H, W\)"):
            PackedConv2d(conv, input_size=bad)
    with pytest.raises(ValueError, match=r"input_size must be \(B, 6, H, W\)"):
        packed_module.pack_weight(torch.randn(2, 6, 3, 3), [1, 1], (1, 4, 8, 8))
    for bad in [(1, 8), (1, 8, 0), (1, 8, 8.5), 8]:
        with pytest.raises(ValueError, match=r"map_size must be \(B, H, W\)"):
            pack_convolutions(nn.Sequential(conv), bad)


def test_input_size_survives_copies_and_pickles():
    packed = PackedConv2d(nn.Conv2d(4, 6, 3, padding=1), input_size=[2, 4, 8, 8])
    buf = io.BytesIO()
    torch.save(packed, buf)
    buf.seek(0)
    for other in (copy.deepcopy(packed), torch.load(buf, weights_only=False)):
        assert other.input_size == (2, 4, 8, 8)


def test_pack_convolutions_packs_every_conv_for_its_input_on_the_map_size():
    block = nn.Sequential(nn.Conv2d(5, 7, 3, padding=1), nn.ReLU(), nn.Conv2d(7, 3, 1))
    packed = pack_convolutions(block, (2, 6, 10))
    assert packed[0].input_size == (2, 5, 6, 10) and packed[2].input_size == (2, 7, 6, 10)
    assert all(m.input_size is None for m in pack_convolutions(block) if isinstance(m, PackedConv2d))


def _gru(context_dim=5):
    from raft_msf.model.update import SepConvGRU

    torch.manual_seed(0)
    return SepConvGRU(hidden_dim=8, input_dim=context_dim + 6, context_dim=context_dim).eval()


def test_a_gru_packed_for_a_map_size_prepares_the_same_passes_once():
    from raft_msf.model.update import PackedSepConvGRU

    gru = _gru()
    per_image, sized = pack_convolutions(gru), PackedSepConvGRU(pack_convolutions(gru), (2, 7, 9))
    assert all(p[name].input_size == (2, p[name].in_channels, 7, 9) for p in sized.passes for name in p)
    h, motion, context = torch.randn(2, 8, 7, 9), torch.randn(2, 6, 7, 9), torch.randn(2, 5, 7, 9)
    with torch.no_grad():
        want, got = gru.prepare(context), sized.prepare(context)
        for w, g in zip(want, got):
            torch.testing.assert_close(g.context_zr, w.context_zr, rtol=1e-5, atol=1e-5)
            torch.testing.assert_close(g.context_q, w.context_q, rtol=1e-5, atol=1e-5)
            assert g.weight_zr.is_mkldnn and g.weight_q.is_mkldnn
        step = sized.step(h, motion, got)
        torch.testing.assert_close(step, gru.step(h, motion, want), rtol=1e-5, atol=1e-5)
        torch.testing.assert_close(step, per_image.step(h, motion, per_image.prepare(context)), rtol=1e-6, atol=1e-6)
        other = torch.randn(1, 5, 4, 11), torch.randn(1, 8, 4, 11), torch.randn(1, 6, 4, 11)  # another size
        torch.testing.assert_close(sized.step(other[1], other[2], sized.prepare(other[0])),
                                   gru.step(other[1], other[2], gru.prepare(other[0])), rtol=1e-5, atol=1e-5)
    for copied in (copy.deepcopy(sized), torch.load(_saved(sized), weights_only=False)):
        with torch.no_grad():
            assert torch.equal(copied.step(h, motion, copied.prepare(context)), step)
    assert sized.state_dict().keys() == gru.state_dict().keys()  # the six convolutions, nothing derived
    other = _gru()
    with torch.no_grad():
        for p in other.parameters():
            p.mul_(-0.5)
        sized.load_state_dict(other.state_dict())  # the prepared passes follow the loaded weights
        torch.testing.assert_close(sized.step(h, motion, sized.prepare(context)),
                                   other.step(h, motion, other.prepare(context)), rtol=1e-5, atol=1e-5)


def _saved(module):
    buf = io.BytesIO()
    torch.save(module, buf)
    buf.seek(0)
    return buf


def test_packed_gru_errors():
    from raft_msf.model.update import PackedSepConvGRU

    with pytest.raises(ValueError, match="context_dim > 0 and a map_size"):
        PackedSepConvGRU(pack_convolutions(_gru(0)), (1, 4, 4))
    with pytest.raises(ValueError, match="map_size must be"):
        PackedSepConvGRU(pack_convolutions(_gru()), (1, 4))
    with pytest.raises(ValueError, match=r"context must be \(B, 5, h, w\)"):
        PackedSepConvGRU(pack_convolutions(_gru()), (1, 4, 4)).prepare(torch.randn(1, 4, 4, 4))
