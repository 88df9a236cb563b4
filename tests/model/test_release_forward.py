"""The released RAFT-MSF, converted, runs as the release: RAFTMSF against an independent model of run_raft.

A release-layout checkpoint (the release's real key names, seeded random weights, non-trivial
batch-norm statistics) is saved as the release saves it, converted with
``convert_released_checkpoint`` and compared with :mod:`tests.model.release_reference` on a rendered
pair at KITTI's aspect ratio (128x416): every iteration's full-resolution disparity and scene flow,
border included. The reference itself was checked against the release's own ``RAFT.run_raft``
(models/raft_sf.py run on the CPU, its ``.cuda()`` calls stubbed) with these weights on this pair:
within 7.5e-8 (disparity) and 1.2e-7 m (scene flow) over 10 iterations, in eval and in training
mode, and the same running statistics after the training-mode calls (AMD EPYC, torch 2.13, the
report of issue 26).
"""

from __future__ import annotations

import dataclasses

import pytest
import torch

from raft_msf.data.synthetic import SyntheticConfig, make_scene, render_frame
from raft_msf.model import load_config
from raft_msf.weights import convert_released_checkpoint, load_weights

from .release_reference import RELEASE_WRAPPER_PREFIX, clone_state, random_release_state, release_run_raft

H, W = 128, 416  # 1/8 grid 16 x 52: every pyramid level keeps >= 2 rows (a 1-row level is NaN in the release)
ITERS = 10  # the release's --iters
# float32, different but equivalent formulations (GRU context folded, fused upsampling and lookup
# kernels, batch norms folded into the convolutions): measured max differences 2.1e-7 (disparity, a
# fraction of W) and 2.4e-6 m (scene flow, up to 0.3 m here) over 10 iterations (AMD EPYC, AVX-512).
DISP_TOL = 1e-5
SF_TOL = 2e-5


def test_release_preset_switches():
    """The release preset is the recommended model with the release's four behaviour switches."""
    release, recommended = load_config("release"), load_config("raft_msf")
    switches = {"disp_init_grad": False, "mask_init": "default", "upsample_padding": "zeros",
                "first_lookup_raw_logit": True}
    assert {k: getattr(release, k) for k in switches} == switches
    assert dataclasses.replace(recommended, **switches) == release
    assert (release.disp_init, release.mask_detach, release.sf_update_scale, release.iters) == ("two_convs", True, 1.0, 10)


def _pair():
    """A rendered pair of the synthetic world (two boxes, two cars) and its intrinsics, (1, 3, H, W) in [0, 1]."""
    scene = make_scene(SyntheticConfig(height=H, width=W, num_cars=2, num_static_boxes=2), "kitti2015", 0)
    images = [torch.from_numpy(render_frame(scene, f, supersample=1)).permute(2, 0, 1)[None].float() / 255 for f in (0, 1)]
    K = torch.from_numpy(scene.K).float()[None]
    return images[0], images[1], K


@pytest.fixture(scope="module")
def release(tmp_path_factory):
    """(release state dict, converted model, directory of its save_weights copy)."""
    state = random_release_state(seed=0)
    ckpt = tmp_path_factory.mktemp("release") / "checkpoint_best.ckpt"
    torch.save({"epoch": 62, "total_loss": 1.0, "state_dict": {RELEASE_WRAPPER_PREFIX + k: v for k, v in state.items()}},
               ckpt)
    out = ckpt.parent / "converted"
    model = convert_released_checkpoint(ckpt, out_dir=out)
    return state, model, out


def _max_diff(a, b) -> float:
    return max(float((x - y).abs().max()) for x, y in zip(a, b))


@pytest.mark.slow  # ~5 s of CPU (10 iterations of the full-size model twice at 128x416)
def test_converted_release_equals_the_release_forward_at_every_iteration(release):
    state, _, out = release
    model = load_weights(out).eval()  # the saved copy: the release's config travels with the weights
    assert model.config == load_config("release")
    img1, img2, K = _pair()
    with torch.no_grad():
        ref_disp, ref_sf = release_run_raft(clone_state(state), img1, img2, K, iters=ITERS)
        pred = model(img1, img2, K)
    assert len(pred.disp) == len(ref_disp) == ITERS
    # the comparison is not vacuous: the estimate moves between iterations and differs across the image
    assert float((ref_disp[-1] - ref_disp[0]).abs().max()) > 100 * DISP_TOL
    assert float((ref_sf[-1] - ref_sf[0]).abs().max()) > 100 * SF_TOL
    assert float(ref_disp[-1].std()) > 100 * DISP_TOL
    for i in range(ITERS):
        assert torch.allclose(pred.disp[i], ref_disp[i], rtol=0, atol=DISP_TOL), (i, float((pred.disp[i] - ref_disp[i]).abs().max()))
        assert torch.allclose(pred.sf[i], ref_sf[i], rtol=0, atol=SF_TOL), (i, float((pred.sf[i] - ref_sf[i]).abs().max()))

    # The tolerance can fail: the recommended model's replicate padding moves the border past it at
    # the first iteration. (Of its other switches, mask_init acts at initialisation, disp_init_grad
    # on gradients, and first_lookup_raw_logit not at all: the first lookup has zero scene flow, and
    # a back-projected point without motion projects onto its own pixel at any depth.)
    for field, value, moves in (("upsample_padding", "replicate", True), ("first_lookup_raw_logit", False, False)):
        other = type(model).from_config(dataclasses.replace(model.config, **{field: value}))
        other.load_state_dict(model.state_dict())
        with torch.no_grad():
            first = other.eval()(img1, img2, K, iters=1)
        gap = max(float((first.disp[0] - ref_disp[0]).abs().max()) / DISP_TOL,
                  float((first.sf[0] - ref_sf[0]).abs().max()) / SF_TOL)
        assert (gap > 10) if moves else (gap < 1), (field, gap)


@pytest.mark.slow  # ~4 s of CPU (five encoder passes of the full-size model at 128x416)
def test_training_mode_per_direction_batch_norm(release):
    """Training mode: the release runs each direction as its own call (batch norm over that call's
    batch, running statistics updated per call); RAFTMSF.forward does the same, and the trainer's
    per-direction passes are those calls. forward_bidirectional (one batch of 2B) is not."""
    from raft_msf.train.trainer import PerDirectionPasses

    state, converted, _ = release
    img1, img2, K = _pair()
    iters = 1  # the context encoder's normalisation acts from the first update
    ref_state = clone_state(state)
    with torch.no_grad():
        ref_fwd = release_run_raft(ref_state, img1, img2, K, iters=iters, training=True)
        ref_bwd = release_run_raft(ref_state, img2, img1, K, iters=iters, training=True)
    results = {}
    for name in ("per_direction", "batched"):
        model = type(converted).from_config(converted.config)
        model.load_state_dict(converted.state_dict())
        model.train()
        runner = PerDirectionPasses(model) if name == "per_direction" else model
        with torch.no_grad():
            fwd, bwd = runner.forward_bidirectional(img1, img2, K, iters=iters)
        gap = max(_max_diff(fwd.disp, ref_fwd[0]) / DISP_TOL, _max_diff(bwd.disp, ref_bwd[0]) / DISP_TOL,
                  _max_diff(fwd.sf, ref_fwd[1]) / SF_TOL, _max_diff(bwd.sf, ref_bwd[1]) / SF_TOL)
        stats = max(float((model.state_dict()[k].double() - ref_state[k].double()).abs().max())
                    for k in model.state_dict() if k.startswith("cnet.") and ("running" in k or "tracked" in k))
        results[name] = (gap, stats)
    assert results["per_direction"][0] <= 1 and results["per_direction"][1] <= 1e-5, results
    assert results["batched"][0] > 10 and results["batched"][1] > 1e-3, results
