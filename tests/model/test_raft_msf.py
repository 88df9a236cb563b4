import dataclasses
import inspect

import pytest
import torch

import raft_msf.model.raft_msf as raft_msf_module
from raft_msf import geometry
from raft_msf.model import RAFTMSF, RAFTMSFConfig, UpdateBlock, load_config

from ._builders import TINY, intrinsics, smooth_pair, tiny_model

H, W = 32, 64  # tiny model: 4 x 8 at 1/8, 2 correlation levels
HD, WD = 64, 128  # default model: 4 levels need 8 x 16 at 1/8


# ---- sizes and config ------------------------------------------------------------------------
def test_default_parameter_count_is_release_without_sf_head():
    model = RAFTMSF()
    # REFERENCE.md §3.7: 6,042,370 printed by the release minus the unused sf_head (298,499).
    assert sum(p.numel() for p in model.parameters()) == 5_743_871
    blocks = {
        "fnet": 1_066_848, "cnet": 1_069_728, "disp_init_head": 296_193,
    }
    for name, count in blocks.items():
        assert sum(p.numel() for p in getattr(model, name).parameters()) == count, name
    ub = model.update_block
    for name, count in {"encoder": 1_206_906, "gru": 1_475_328, "mask": 443_200}.items():
        assert sum(p.numel() for p in getattr(ub, name).parameters()) == count, name
    heads = sum(p.numel() for p in ub.disp_head.parameters()) + sum(p.numel() for p in ub.sf_head.parameters())
    assert heads == 185_668


def test_config_mirrors_constructor():
    params = inspect.signature(RAFTMSF.__init__).parameters
    ctor = {k: v.default for k, v in params.items() if k != "self"}
    fields = {f.name: f.default for f in dataclasses.fields(RAFTMSFConfig)}
    assert list(ctor) == list(fields)
    for name, default in ctor.items():
        expected = fields[name]
        assert (tuple(default) if isinstance(default, (list, tuple)) else default) == expected, name


def test_config_round_trips(tmp_path):
    cfg = RAFTMSFConfig(**TINY, disp_init="one_conv", mask_detach=False)
    assert RAFTMSFConfig.from_dict(cfg.to_dict()) == cfg
    assert RAFTMSFConfig.from_json(cfg.to_json()) == cfg
    cfg.to_yaml(tmp_path / "m.yaml")
    cfg.to_json(tmp_path / "m.json")
    assert RAFTMSFConfig.from_yaml(tmp_path / "m.yaml") == cfg
    assert RAFTMSFConfig.from_file(tmp_path / "m.json") == cfg
    assert RAFTMSF.from_config(cfg).config == cfg
    assert not list(tmp_path.glob(".*tmp*"))


def test_config_errors():
    with pytest.raises(ValueError, match="unknown RAFTMSFConfig field.*hiden_dim"):
        RAFTMSFConfig.from_dict({"hiden_dim": 3})
    with pytest.raises(ValueError, match="disp_init must be one of"):
        RAFTMSF(disp_init="three_convs")
    with pytest.raises(ValueError, match="encoder_dims"):
        RAFTMSFConfig(encoder_dims=(1, 2))


def test_presets():
    assert load_config("raft_msf") == RAFTMSFConfig()
    small = load_config("small")
    n = sum(p.numel() for p in RAFTMSF.from_config(small).parameters())
    assert n < 1_500_000
    with pytest.raises(ValueError, match="neither a preset"):
        load_config("no_such_model")


# ---- forward -----------------------------------------------------------------------------------
def test_shapes_and_iterations():
    model = tiny_model()
    img1, img2 = smooth_pair(2, H, W)
    out = model(img1, img2, intrinsics(2, H, W))
    assert len(out) == len(out.disp) == len(out.sf) == len(out.flow) == TINY["iters"]
    for d, s, f in zip(out.disp, out.sf, out.flow):
        assert d.shape == (2, 1, H, W) and s.shape == (2, 3, H, W) and f.shape == (2, 2, H, W)
        assert d.dtype == torch.float32
        assert bool(((d > 0) & (d < 0.3)).all())
    assert len(model(img1, img2, intrinsics(2, H, W), iters=1)) == 1


@pytest.mark.parametrize("mode", ["train", "eval", "inference"])
def test_final_only_gives_the_last_iteration_alone(mode):
    """final_only=True: one entry, the same bits as the last of the full run (skipping the mask head
    of the other iterations changes no state); also bidirectional, and gradients still flow."""
    model = tiny_model()
    model.train(mode == "train")
    img1, img2 = smooth_pair(2, H, W)
    K = intrinsics(2, H, W)
    ctx = torch.inference_mode() if mode == "inference" else torch.enable_grad()
    with ctx:
        torch.manual_seed(0)
        full = model(img1, img2, K)
        torch.manual_seed(0)
        last = model(img1, img2, K, final_only=True)
        fwd_full, bwd_full = model.forward_bidirectional(img1, img2, K)
        fwd_last, bwd_last = model.forward_bidirectional(img1, img2, K, final_only=True)
    for got, want in ((last, full), (fwd_last, fwd_full), (bwd_last, bwd_full)):
        assert len(got) == len(got.disp) == len(got.sf) == len(got.flow) == 1
        for a, b in zip(got.disp + got.sf + got.flow, (want.disp[-1], want.sf[-1], want.flow[-1])):
            assert torch.equal(a, b)
    if mode == "train":
        names = _grad_names(model, last.disp[-1].mean() + last.sf[-1].mean())
        assert "update_block.mask.0.weight" in names and "fnet.conv1.weight" in names


def test_default_model_smoke():
    torch.manual_seed(0)
    model = RAFTMSF(iters=2)
    img1, img2 = smooth_pair(1, HD, WD)
    out = model(img1, img2, intrinsics(1, HD, WD))
    assert len(out) == 2 and out.sf[-1].shape == (1, 3, HD, WD)
    assert all(torch.isfinite(t).all() for t in out.disp + out.sf + out.flow)


def test_flow_is_induced_by_disp_and_sf_with_input_K():
    model = tiny_model()
    img1, img2 = smooth_pair(1, H, W)
    K = intrinsics(1, H, W)
    out = model(img1, img2, K)
    for d, s, f in zip(out.disp, out.sf, out.flow):
        torch.testing.assert_close(f, geometry.scene_flow_to_optical_flow(d, s, K), rtol=1e-4, atol=1e-3)


def test_input_errors():
    model = tiny_model()
    img = torch.rand(1, 3, H, W)
    K = intrinsics(1, H, W)
    with pytest.raises(ValueError, match=r"multiples of 8, got 28x64"):
        model(img[..., :28, :], img[..., :28, :], K)
    with pytest.raises(ValueError, match="same shape"):
        model(img, torch.rand(1, 3, H, W + 8), K)
    with pytest.raises(ValueError, match=r"\(B, 3, 3\)"):
        model(img, img, K[0])
    with pytest.raises(ValueError, match="batch"):
        model(img, img, intrinsics(2, H, W))
    with pytest.raises(ValueError, match=r"\(B, 3, H, W\)"):
        model(img[:, :1], img[:, :1], K)
    bad = K.clone()
    bad[0, 0, 0] = -1
    with pytest.raises(ValueError, match="positive focal"):
        model(img, img, bad)


def test_bidirectional_equals_two_single_runs_in_eval():
    model = tiny_model().eval()  # BN uses running stats, so batching the directions changes nothing
    img1, img2 = smooth_pair(2, H, W)
    K = intrinsics(2, H, W)
    K2 = K.clone()
    K2[:, 0, 2] += 1.5
    fwd, bwd = model.forward_bidirectional(img1, img2, K, K2)
    ref_f, ref_b = model(img1, img2, K), model(img2, img1, K2)
    for a, b in ((fwd, ref_f), (bwd, ref_b)):
        assert len(a) == len(b)
        for x, y in zip(a.disp + a.sf + a.flow, b.disp + b.sf + b.flow):
            torch.testing.assert_close(x, y, rtol=1e-4, atol=1e-5)


def _grad_names(model, loss):
    model.zero_grad(set_to_none=True)
    loss.backward()
    return {n for n, p in model.named_parameters() if p.grad is not None}


@pytest.mark.parametrize("mask_init", ["default", "bilinear"])
def test_every_parameter_gets_a_gradient(mask_init):
    model = tiny_model(mask_init=mask_init).train()
    img1, img2 = smooth_pair(2, H, W)
    fwd, bwd = model.forward_bidirectional(img1, img2, intrinsics(2, H, W))
    loss = sum(t.mean() for o in (fwd, bwd) for t in o.disp + o.sf + o.flow)
    model.zero_grad(set_to_none=True)
    loss.backward()
    # The bilinear start zeroes the mask head's last weights, so its first conv learns from the
    # second step on (like a zero-initialised residual branch).
    silent = {"update_block.mask.0.weight", "update_block.mask.0.bias"} if mask_init == "bilinear" else set()
    for name, p in model.named_parameters():
        assert p.grad is not None, name
        assert torch.isfinite(p.grad).all(), name
        assert (p.grad.abs().sum() > 0) == (name not in silent), name


def test_default_model_every_parameter_gets_a_gradient():
    torch.manual_seed(0)
    model = RAFTMSF(iters=2).train()
    img1, img2 = smooth_pair(1, HD, WD)
    fwd, bwd = model.forward_bidirectional(img1, img2, intrinsics(1, HD, WD))
    loss = sum(t.mean() for o in (fwd, bwd) for t in o.disp + o.sf)
    names = _grad_names(model, loss)
    assert names == {n for n, _ in model.named_parameters()}


def test_disp_init_grad_switch():
    img1, img2 = smooth_pair(1, H, W)
    K = intrinsics(1, H, W)
    for flag in (True, False):
        model = tiny_model(disp_init_grad=flag)
        out = model(img1, img2, K)
        names = _grad_names(model, sum(d.mean() for d in out.disp))
        has_init = any(n.startswith("disp_init_head.") for n in names)
        assert has_init == flag  # release (False): the init head never learns


@pytest.mark.parametrize("kind, n_params", [("zero", 0), ("one_conv", 32 * 9 + 1), ("two_convs", 32 * 8 * 9 + 8 + 8 * 9 + 1)])
def test_disp_init_kinds(kind, n_params):
    model = tiny_model(disp_init=kind)
    assert sum(p.numel() for p in model.disp_init_head.parameters()) == n_params
    if kind == "zero":
        # With a zero disparity update, every estimate stays at sigmoid(0) * 0.3 (interior: convex weights).
        last = model.update_block.disp_head[-1]
        torch.nn.init.zeros_(last.weight)
        torch.nn.init.zeros_(last.bias)
        img1, img2 = smooth_pair(1, H, W)
        out = model(img1, img2, intrinsics(1, H, W))
        for d in out.disp:
            inner = d[..., 8:-8, 8:-8]
            torch.testing.assert_close(inner, torch.full_like(inner, 0.15))


def _record_first_lookup(monkeypatch, model, img1, img2, K):
    calls = []
    original = raft_msf_module.project_scene_flow

    def spy(disp, sf, K_, baseline=0.54, *args):
        calls.append(disp.detach().clone())
        return original(disp, sf, K_, baseline, *args)

    monkeypatch.setattr(raft_msf_module, "project_scene_flow", spy)
    model(img1, img2, K, iters=1)
    monkeypatch.setattr(raft_msf_module, "project_scene_flow", original)
    return calls[0]  # the first call is the 1/8 lookup projection


def test_first_lookup_raw_logit_switch(monkeypatch):
    img1, img2 = smooth_pair(1, H, W)
    K = intrinsics(1, H, W)
    d_paper = _record_first_lookup(monkeypatch, tiny_model(), img1, img2, K)
    d_release = _record_first_lookup(monkeypatch, tiny_model(first_lookup_raw_logit=True), img1, img2, K)
    assert d_paper.shape == (1, 1, H // 8, W // 8)
    assert bool(((d_paper > 0) & (d_paper < 0.3)).all())
    # release: logit * 0.3; paper: sigmoid(logit) * 0.3 of the same logit
    torch.testing.assert_close(torch.sigmoid(d_release / 0.3) * 0.3, d_paper)
    assert not torch.allclose(d_release, d_paper)


def test_sf_update_scale_scales_the_first_scene_flow_update():
    img1, img2 = smooth_pair(1, H, W)
    K = intrinsics(1, H, W)
    base = tiny_model().eval()
    scaled = tiny_model(sf_update_scale=2.5).eval()
    scaled.load_state_dict(base.state_dict())
    with torch.no_grad():
        out1 = base(img1, img2, K, iters=1)
        out2 = scaled(img1, img2, K, iters=1)
    assert out1.sf[-1].abs().max() > 0
    # One update from sf = 0: the same disparity, 2.5x the scene flow (convex upsampling is linear).
    torch.testing.assert_close(out2.disp[-1], out1.disp[-1])
    torch.testing.assert_close(out2.sf[-1], 2.5 * out1.sf[-1])
    for bad in (0.0, -1.0, float("nan")):
        with pytest.raises(ValueError, match="sf_update_scale must be a positive finite number"):
            RAFTMSF(sf_update_scale=bad)


@pytest.mark.parametrize("mask_detach", [True, False])
def test_mask_detach_switch(mask_detach):
    torch.manual_seed(0)
    block = UpdateBlock(corr_channels=18, hidden_dim=8, context_dim=8, motion_corr_dims=(8, 8),
                        motion_state_dims=(4, 4), motion_dim=16, head_dims=(4, 4), mask_dim=8, mask_detach=mask_detach)
    b, h, w = 1, 4, 5
    net = torch.rand(b, 8, h, w, requires_grad=True)
    net_out, mask, dd, dsf = block(net, block.prepare(torch.rand(b, 8, h, w)), torch.rand(b, 18, h, w), torch.rand(b, 2, h, w),
                                   torch.rand(b, 1, h, w), torch.rand(b, 3, h, w))
    assert mask.shape == (b, 576, h, w) and dd.shape == (b, 1, h, w) and dsf.shape == (b, 3, h, w)
    # A loss on the mask only: reaches the GRU (and the incoming hidden state) iff the mask is not detached.
    gru_params = list(block.gru.parameters())
    grads = torch.autograd.grad(mask.square().sum(), gru_params + [net], allow_unused=True, retain_graph=True)
    reached = any(g is not None and g.abs().sum() > 0 for g in grads)
    assert reached == (not mask_detach)
    mask_grads = torch.autograd.grad(mask.sum(), list(block.mask.parameters()))
    assert all(g is not None for g in mask_grads)


def test_alternate_corr_gives_same_outputs():
    img1, img2 = smooth_pair(1, H, W)
    K = intrinsics(1, H, W)
    a = tiny_model()(img1, img2, K)
    b = tiny_model(alternate_corr=True)(img1, img2, K)
    for x, y in zip(a.disp + a.sf, b.disp + b.sf):
        torch.testing.assert_close(x, y, rtol=1e-4, atol=1e-5)


def test_deterministic():
    img1, img2 = smooth_pair(1, H, W)
    K = intrinsics(1, H, W)
    m1, m2 = tiny_model(seed=3), tiny_model(seed=3)
    o1, o2, o3 = m1(img1, img2, K), m2(img1, img2, K), m1(img1, img2, K)
    for x, y, z in zip(o1.disp + o1.sf + o1.flow, o2.disp + o2.sf + o2.flow, o3.disp + o3.sf + o3.flow):
        assert torch.equal(x, y) and torch.equal(x, z)
    assert not torch.equal(o1.disp[-1], tiny_model(seed=4)(img1, img2, K).disp[-1])


@pytest.mark.parametrize("mask_detach", [True, False])
def test_mask_detach_in_model(mask_detach):
    # Zero last layers of both update heads: the states never change, so the upsampled outputs
    # depend on the GRU only through the mask (the heads' backward passes zero through W = 0).
    # PyTorch's mask init: the bilinear one starts with zero last weights, which block that path too.
    model = tiny_model(mask_detach=mask_detach, mask_init="default")
    for head in (model.update_block.disp_head, model.update_block.sf_head):
        torch.nn.init.zeros_(head[-1].weight)
        torch.nn.init.zeros_(head[-1].bias)
    img1, img2 = smooth_pair(1, H, W)
    out = model(img1, img2, intrinsics(1, H, W))
    model.zero_grad(set_to_none=True)
    sum((d - 0.1).square().mean() for d in out.disp).backward()
    gru_grad = sum(p.grad.abs().sum() for p in model.update_block.gru.parameters() if p.grad is not None)
    mask_grad = sum(p.grad.abs().sum() for p in model.update_block.mask.parameters())
    assert mask_grad > 0
    assert (gru_grad > 0) == (not mask_detach)


def test_kernel_and_reference_paths_agree():
    from raft_msf.ops import reference_mode

    model = tiny_model()
    img1, img2 = smooth_pair(1, H, W)
    K = intrinsics(1, H, W)
    a = model(img1, img2, K)
    with reference_mode():
        b = model(img1, img2, K)
    for x, y in zip(a.disp + a.sf + a.flow, b.disp + b.sf + b.flow):
        torch.testing.assert_close(x, y, rtol=1e-4, atol=1e-4)


@pytest.mark.slow
def test_whole_model_compiles_fullgraph_and_matches_eager():
    """torch.compile(fullgraph=True) of the whole model: no graph break (input checks, CorrBlock,
    the update loop, the warps), for inference and for a training step with backward."""
    img1, img2 = smooth_pair(1, H, W)
    K = intrinsics(1, H, W)
    model = tiny_model().eval()
    with torch.no_grad():
        eager = model(img1, img2, K)
        compiled = torch.compile(model, fullgraph=True, backend="aot_eager")(img1, img2, K)
    # eager inference runs the packed inference copies, the compiled graph the modules: float reassociation
    for x, y in zip(eager.disp + eager.sf + eager.flow, compiled.disp + compiled.sf + compiled.flow):
        torch.testing.assert_close(y, x, rtol=1e-4, atol=1e-5)

    def loss(fwd, bwd):
        return sum(d.mean() for d in fwd.disp + bwd.disp) + sum(s.abs().mean() for s in fwd.sf + bwd.sf)

    model.train()
    twin = tiny_model().train()
    loss(*model.forward_bidirectional(img1, img2, K)).backward()
    step = torch.compile(twin.forward_bidirectional, fullgraph=True, backend="aot_eager")
    loss(*step(img1, img2, K)).backward()
    for (name, p), q in zip(model.named_parameters(), twin.parameters()):
        assert (p.grad is None) == (q.grad is None), name
        if p.grad is not None:
            torch.testing.assert_close(q.grad, p.grad, rtol=1e-4, atol=1e-7, msg=name)
