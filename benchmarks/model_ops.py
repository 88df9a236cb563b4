"""The model-level pieces this project writes differently from the release, timed side by side.

Usage: python benchmarks/model_ops.py [--quick] [--out PATH]

Cases (float32, each pair checked for agreement before timing; medians of blocked_autorange):
  * point norm of a (2, 3, H, W) map: ``raft_msf.losses._utils.channel_norm`` vs the release's
    ``Tensor.norm(p=2, dim=1, keepdim=True)``, forward and forward + backward;
  * convex upsampling of a (B, 4, h, w) map (disparity + scene flow) with a (B, 576, h, w) mask:
    the fused kernel ``raft_msf.ops.convex_upsample`` (what eval mode runs; a channels-last mask,
    as the model's mask head gives there, and a contiguous one) and the pure-torch
    ``raft_msf.ops.reference.convex_upsample`` (what training runs) vs the release's two
    RAFT-style calls (``benchmarks/release.py``), without autograd (inference) and forward +
    backward, B = 1 and 2;
  * the GRU's 10 updates of one image pair at the release's widths (hidden, context and motion
    128 channels): ``SepConvGRU.prepare`` once + 10 ``step`` calls vs the release's GRU on
    [context, motion] in every update (``benchmarks/release.py``), without autograd and forward +
    backward (gradients to the hidden state, context, motion features and weights), B = 1 and 2;
  * memory layout (the channels-last encoders of float32 inference): single convolutions at the
    encoders' and the update block's shapes, contiguous vs channels-last input (forward, no
    autograd); the encoders' instance norm: torch's on a contiguous and on a channels-last input
    vs ``raft_msf.model.encoder.InstanceNorm2d`` on a channels-last input; the encoders (fnet on
    both images + cnet) of the release-size model contiguous vs channels-last, eval without
    autograd and training-mode forward + backward; fnet on the image pair channels-last as one
    batch of 2 vs image by image (what the model's inference runs); the context encoder with
    its batch norms vs folded into its convolutions (``fold_batch_norms``, eval); the GRU's
    tanh of a hidden-state map: torch.tanh vs 2 sigmoid(2x) - 1 in place (no autograd);
  * the convolution share of one release-formulation inference call of the release-size model
    (10 iterations, torch.profiler): total / convolution time bounds any float32 speed-up that
    leaves the (shared) convolutions as they are.
Sizes: the paper's 256x832 (1/8 grid 32x104); ``--quick``: 64x192, the small model, 2 iterations.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
import common  # noqa: E402
from release import release_formulation, release_gru_step, release_norm, release_upsample  # noqa: E402

from raft_msf.losses._utils import channel_norm  # noqa: E402
import raft_msf.ops as ops  # noqa: E402
from raft_msf.model import RAFTMSF, SepConvGRU, load_config  # noqa: E402
from raft_msf.model.encoder import InstanceNorm2d, fold_batch_norms  # noqa: E402
from raft_msf.model.packed import PackedConv2d, pack_convolutions, packing_available  # noqa: E402
from raft_msf.model.frozen import _run_channels_last  # noqa: E402  (the optimize() snapshot's encoders)
from raft_msf.model.update import _tanh_  # noqa: E402

CL = torch.channels_last


def _ms(fn, min_run_time):
    return common.measure(fn, min_run_time)["median_s"] * 1e3


def norm_cases(h, w, min_run_time):
    g = torch.Generator().manual_seed(0)
    x = torch.randn(2, 3, h, w, generator=g, requires_grad=True)
    torch.testing.assert_close(channel_norm(x), release_norm(x))
    rows = []
    for name, fn in (("channel_norm", channel_norm), ("Tensor.norm (release)", release_norm)):
        with torch.no_grad():
            fwd = _ms(lambda: fn(x), min_run_time)
        both = _ms(lambda: torch.autograd.grad(fn(x).sum(), x), min_run_time)
        rows.append({"case": f"point norm (2, 3, {h}, {w})", "impl": name, "fwd_ms": fwd, "fwd_bwd_ms": both})
    return rows


def upsample_cases(h8, w8, min_run_time):
    rows = []
    for b in (1, 2):
        g = torch.Generator().manual_seed(b)
        x = torch.randn(b, 4, h8, w8, generator=g, requires_grad=True)
        mask = torch.randn(b, 576, h8, w8, generator=g, requires_grad=True)
        mask_cl = mask.detach().contiguous(memory_format=torch.channels_last).requires_grad_()
        impls = {
            "fused kernel, channels-last mask (eval)": lambda: ops.convex_upsample(x, mask_cl, 8, "replicate"),
            "fused kernel, contiguous mask": lambda: ops.convex_upsample(x, mask, 8, "replicate"),
            "pure torch (training)": lambda: ops.reference.convex_upsample(x, mask, 8, "replicate"),
            "RAFT, 2 calls (release)": lambda: release_upsample(x, mask, 8, "replicate"),
        }
        gout = torch.randn(b, 4, 8 * h8, 8 * w8, generator=g)
        release = impls["RAFT, 2 calls (release)"]
        with torch.no_grad():
            want = release()
            for fn in impls.values():
                torch.testing.assert_close(fn(), want, rtol=1e-5, atol=1e-5)
        for name, fn in impls.items():
            inputs = (x, mask_cl if "channels-last" in name else mask)
            for a, r in zip(torch.autograd.grad(fn(), inputs, gout), torch.autograd.grad(release(), (x, mask), gout)):
                torch.testing.assert_close(a, r, rtol=1e-4, atol=1e-5)
            with torch.no_grad():
                fwd = _ms(fn, min_run_time)
            both = _ms(lambda: torch.autograd.grad(fn(), inputs, gout), min_run_time)
            rows.append({"case": f"convex upsampling B{b} C4 {h8}x{w8}", "impl": name, "fwd_ms": fwd, "fwd_bwd_ms": both})
    return rows


def gru_cases(h8, w8, min_run_time, width=128, updates=10):
    torch.manual_seed(0)
    gru = SepConvGRU(width, 2 * width, width)
    rows = []
    for b in (1, 2):
        g = torch.Generator().manual_seed(b)
        h0 = torch.tanh(torch.randn(b, width, h8, w8, generator=g)).requires_grad_()
        context = torch.randn(b, width, h8, w8, generator=g, requires_grad=True)
        motions = [torch.randn(b, width, h8, w8, generator=g, requires_grad=True) for _ in range(updates)]
        inputs = [h0, context, *motions, *gru.parameters()]

        def ours():
            prepared, h = gru.prepare(context), h0
            for motion in motions:
                h = gru.step(h, motion, prepared)
            return h

        def rel():
            h = h0
            for motion in motions:
                h = release_gru_step(gru, h, motion, context)
            return h

        gout = torch.randn(b, width, h8, w8, generator=g)
        with torch.no_grad():
            torch.testing.assert_close(ours(), rel(), rtol=1e-4, atol=1e-5)
        for a, r in zip(torch.autograd.grad(ours(), inputs, gout), torch.autograd.grad(rel(), inputs, gout)):
            torch.testing.assert_close(a, r, rtol=1e-3, atol=1e-4 * float(r.abs().max()))
        for name, fn in (("prepare + step", ours), ("per-update (release)", rel)):
            with torch.no_grad():
                fwd = _ms(fn, min_run_time)
            both = _ms(lambda: torch.autograd.grad(fn(), inputs, gout), min_run_time)
            rows.append({"case": f"GRU {updates} updates B{b} {h8}x{w8}", "impl": name, "fwd_ms": fwd, "fwd_bwd_ms": both})
    return rows


def layout_cases(config, h, w, min_run_time):
    """Contiguous vs channels-last: convolutions at the model's shapes, the instance norm, the encoders."""
    cfg = load_config(config)
    d0, d1, d2 = cfg.encoder_dims
    hd, cd = cfg.hidden_dim, cfg.context_dim
    corr = cfg.corr_levels * (2 * cfg.corr_radius + 1) ** 2
    h8, w8 = h // 8, w // 8
    convs = [  # (in, out, kernel, stride, input height, input width)
        (3, d0, 7, 2, h, w), (d0, d0, 3, 1, h // 2, w // 2), (d1, d1, 3, 1, h // 4, w // 4), (d2, d2, 3, 1, h8, w8),
        (corr, cfg.motion_corr_dims[0], 1, 1, h8, w8), (hd + cd, hd + cd, (1, 5), 1, h8, w8),
        (1, cfg.motion_state_dims[0], 7, 1, h8, w8), (3, cfg.motion_state_dims[0], 7, 1, h8, w8),  # state branches
        (hd, cfg.head_dims[0], 3, 1, h8, w8),  # a head's first
        (hd, cfg.mask_dim, 3, 1, h8, w8), (cfg.mask_dim, 9 * 8 ** 2, 1, 1, h8, w8),  # the mask head
    ]
    rows = []
    with torch.no_grad():
        for cin, cout, k, stride, ih, iw in convs:
            torch.manual_seed(0)
            pad = (k[0] // 2, k[1] // 2) if isinstance(k, tuple) else k // 2
            conv = torch.nn.Conv2d(cin, cout, k, stride=stride, padding=pad)
            x = torch.randn(1, cin, ih, iw, generator=torch.Generator().manual_seed(1))
            xc = x.contiguous(memory_format=CL)
            torch.testing.assert_close(conv(xc), conv(x), rtol=1e-4, atol=1e-4)
            impls = [("contiguous", conv, x), ("channels-last", conv, xc)]
            if packing_available():
                packed = PackedConv2d(conv)
                torch.testing.assert_close(packed(xc), conv(x), rtol=1e-4, atol=1e-4)
                impls.append(("channels-last, packed", packed, xc))
            ks = "x".join(map(str, k)) if isinstance(k, tuple) else f"{k}x{k}"
            for impl, fn, inp in impls:
                rows.append({"case": f"conv {cin}->{cout} {ks}/{stride} at {ih}x{iw}", "impl": impl,
                             "fwd_ms": _ms(lambda: fn(inp), min_run_time), "fwd_bwd_ms": None})
        x = torch.randn(1, d0, h // 2, w // 2, generator=torch.Generator().manual_seed(2))
        xc = x.contiguous(memory_format=CL)
        ref, ours = torch.nn.InstanceNorm2d(d0), InstanceNorm2d(d0)
        torch.testing.assert_close(ours(xc), ref(x), rtol=1e-4, atol=1e-4)
        for impl, fn in (("torch, contiguous", lambda: ref(x)), ("torch, channels-last", lambda: ref(xc)),
                         ("InstanceNorm2d, channels-last", lambda: ours(xc))):
            rows.append({"case": f"instance norm (1, {d0}, {h // 2}, {w // 2})", "impl": impl,
                         "fwd_ms": _ms(fn, min_run_time), "fwd_bwd_ms": None})
    torch.manual_seed(0)
    model = RAFTMSF.from_config(cfg)
    g = torch.Generator().manual_seed(3)
    pair = torch.rand(2, 3, h, w, generator=g)
    img1 = pair[:1].contiguous()

    def encoders(layout):
        f = model.fnet(pair.contiguous(memory_format=layout)).contiguous()
        c = model.cnet(img1.contiguous(memory_format=layout)).contiguous()
        return f, c

    def train_step(layout):
        model.zero_grad(set_to_none=True)
        f, c = encoders(layout)
        (f.square().mean() + c.square().mean()).backward()

    model.eval()
    with torch.no_grad():
        for a, b in zip(encoders(torch.contiguous_format), encoders(CL)):
            torch.testing.assert_close(b, a, rtol=1e-3, atol=1e-3)
        fwd = {name: _ms(lambda: encoders(layout), min_run_time)
               for name, layout in (("contiguous", torch.contiguous_format), ("channels-last", CL))}
        pair_cl = pair.contiguous(memory_format=CL)
        fnet_packed = pack_convolutions(model.fnet)  # an unpacked copy where packing_available() is False
        fnet_runs = (("batch of 2", lambda: model.fnet(pair_cl).contiguous()),
                     ("image by image (the snapshot's)", lambda: _run_channels_last(model.fnet, pair)),
                     ("image by image, packed", lambda: _run_channels_last(fnet_packed, pair)))
        for _, fn in fnet_runs[1:]:
            torch.testing.assert_close(fn(), fnet_runs[0][1](), rtol=1e-4, atol=1e-4)
        for impl, fn in fnet_runs:
            rows.append({"case": f"fnet on the pair, channels-last {h}x{w}", "impl": impl,
                         "fwd_ms": _ms(fn, min_run_time), "fwd_bwd_ms": None})
        img1_cl = img1.contiguous(memory_format=CL)
        folded = fold_batch_norms(model.cnet)
        folded_packed = pack_convolutions(folded)
        for enc in (folded, folded_packed):
            torch.testing.assert_close(enc(img1_cl), model.cnet(img1_cl), rtol=1e-4, atol=1e-4)
        for impl, enc in (("batch norms", model.cnet), ("folded (the snapshot's)", folded), ("folded, packed", folded_packed)):
            rows.append({"case": f"cnet eval, channels-last {h}x{w}", "impl": impl,
                         "fwd_ms": _ms(lambda: enc(img1_cl), min_run_time), "fwd_bwd_ms": None})
        x = torch.randn(1, hd, h8, w8, generator=torch.Generator().manual_seed(4))
        torch.testing.assert_close(_tanh_(x.clone()), torch.tanh(x), rtol=0, atol=2e-7)
        for impl, fn in (("torch.tanh", lambda: torch.tanh(x)), ("2 sigmoid(2x) - 1 (the GRU's, in place)",
                                                               lambda: _tanh_(x.clone()))):
            rows.append({"case": f"tanh (1, {hd}, {h8}, {w8})", "impl": impl,
                         "fwd_ms": _ms(fn, min_run_time), "fwd_bwd_ms": None})
    model.train()  # batch norm in training mode, as in a training step
    both = {name: _ms(lambda: train_step(layout), min_run_time)
            for name, layout in (("contiguous", torch.contiguous_format), ("channels-last", CL))}
    for name in fwd:
        rows.append({"case": f"encoders (fnet x2 + cnet) {h}x{w}", "impl": name, "fwd_ms": fwd[name],
                     "fwd_bwd_ms": both[name]})
    return rows


def conv_share(config, h, w, iters):
    torch.manual_seed(0)
    model = RAFTMSF.from_config(load_config(config)).eval()
    g = torch.Generator().manual_seed(0)
    img1, img2 = torch.rand(1, 3, h, w, generator=g), torch.rand(1, 3, h, w, generator=g)
    f = 721.5 * w / 1242.0
    K = torch.tensor([[[f, 0.0, (w - 1) / 2], [0.0, f, (h - 1) / 2], [0.0, 0.0, 1.0]]])
    with release_formulation(), torch.inference_mode():
        model(img1, img2, K, iters=iters)  # warm-up
        t0 = time.perf_counter()
        model(img1, img2, K, iters=iters)
        total = time.perf_counter() - t0
        with torch.profiler.profile(activities=[torch.profiler.ProfilerActivity.CPU]) as prof:
            t0 = time.perf_counter()
            model(img1, img2, K, iters=iters)
            profiled = time.perf_counter() - t0
    conv = sum(e.self_cpu_time_total for e in prof.key_averages() if "convolution" in e.key) / 1e6
    return {"size": [h, w], "config": config, "iters": iters, "total_s": total, "profiled_s": profiled,
            "convolution_s": conv, "share": conv / profiled, "bound": profiled / conv}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="64x192, the small model, 2 iterations, short timings")
    parser.add_argument("--out", default=None, help="JSON path (default benchmarks/results/model_ops[_quick].json)")
    args = parser.parse_args(argv)
    h, w = (64, 192) if args.quick else (256, 832)
    min_run_time = 0.05 if args.quick else 0.5
    started = time.perf_counter()
    rows = norm_cases(h, w, min_run_time) + upsample_cases(h // 8, w // 8, min_run_time)
    rows += gru_cases(h // 8, w // 8, min_run_time, width=16 if args.quick else 128)
    config = "small" if args.quick else "raft_msf"
    rows += layout_cases(config, h, w, min_run_time)
    share = conv_share(config, h, w, 2 if args.quick else 10)
    print(f"{'case':42s} {'implementation':36s} {'fwd ms':>9s} {'fwd+bwd ms':>11s}")
    for r in rows:
        both = "-" if r["fwd_bwd_ms"] is None else f"{r['fwd_bwd_ms']:.2f}"
        print(f"{r['case']:42s} {r['impl']:36s} {r['fwd_ms']:9.2f} {both:>11s}")
    print(f"release-formulation inference {h}x{w} ({share['config']}, {share['iters']} iterations): "
          f"{share['profiled_s']:.3f} s profiled, convolutions {share['convolution_s']:.3f} s "
          f"({100 * share['share']:.0f} %): a float32 speed-up that keeps these convolutions is at most "
          f"{share['bound']:.2f}x (the GRU rows above remove a third of the GRU's; the model's inference "
          f"copy runs the update block's with weights packed once, faster than these calls)")
    meta = common.metadata()
    meta["wall_s"] = time.perf_counter() - started
    out = Path(args.out) if args.out else common.ROOT / "benchmarks" / "results" / (
        "model_ops_quick.json" if args.quick else "model_ops.json")
    common.write_json_atomic(out, {"meta": meta, "rows": rows, "conv_share": share})
    cpu = common.cpu_info()
    print(f"CPU {cpu['cpu_model']} ({', '.join(cpu['isa_flags'])}), kernel copy {cpu['kernel_isa']}; threads {torch.get_num_threads()} -> {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
