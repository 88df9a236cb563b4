"""Golden test of RAFT-MSF's recurrence: per-iteration disparity, scene flow, lookup coordinates and gradients.

A seeded small model (the ``small`` preset with non-default switches, so that they matter)
runs on a fixed, rendered road scene at a KITTI aspect ratio. Per iteration the test compares,
against tests/model/golden/recurrence.json:

* the full-resolution disparity and scene flow at 64 fixed pixels, and each map's mean and
  mean absolute value (per channel);
* the displacement ``coords - grid`` that each correlation lookup is asked for (recorded by
  a CorrBlock subclass patched into raft_msf.model.raft_msf), at 64 fixed 1/8-grid pixels, with
  its mean and mean absolute value;
* with autograd on: the gradient norm of each parameter group for a fixed weighting of every
  iteration's outputs (this is what sees the detaches: mask head, init head, states).

The values are pinned for the plain model (``model(...)`` in eval mode). They are summaries, not
bits: each ISA copy of the kernels and the pure-torch reference path (``RAFT_MSF_REFERENCE=1``)
meet the tolerances below, and one-line bugs of the recurrence miss them by orders of magnitude
(measured: see TOLERANCES).

Regenerate, after a deliberate change of the model's numbers (and say why in the commit)::

    python tests/model/golden/regenerate.py
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any, Dict, List

import numpy as np
import pytest
import torch

from raft_msf.model import RAFTMSF, load_config
from raft_msf.model import raft_msf as raft_msf_module

GOLDEN_PATH = Path(__file__).resolve().parent / "golden" / "recurrence.json"
REGENERATE = "python tests/model/golden/regenerate.py"

#: Network input: 64 x 208 keeps 256 x 832's aspect ratio (3.25, KITTI's evaluation size).
HEIGHT, WIDTH = 64, 208
#: The model: the 'small' preset with a scene-flow step scale != 1 and PyTorch's init of the mask
#: head (the release's; 'bilinear' starts its last weight at zero, so the mask head would pass no
#: gradient to the hidden state and a lost detach would not show), so that these code paths change
#: the numbers. The release's first lookup (raw logit, REFERENCE.md §3.6 item 1) is on, though it
#: cannot change any number while the scene flow starts at zero: the first projection is then the
#: identity whatever the disparity (measured: swapping the switch moves nothing beyond 4e-8).
MODEL_OVERRIDES: Dict[str, Any] = {"first_lookup_raw_logit": True, "sf_update_scale": 0.5, "mask_init": "default", "iters": 4}
MODEL_SEED = 20240530
#: Fixed pixels sampled per map (full resolution and the 1/8 lookup grid).
NUM_PIXELS = 64
PIXEL_SEED = 7
#: KITTI's rectified camera 02 (2011_09_26: f = 721.5377 px, c = (609.5593, 172.8540) px at 1242 x 375),
#: scaled to the network size.
KITTI_F, KITTI_CX, KITTI_CY, KITTI_W, KITTI_H = 721.5377, 609.5593, 172.8540, 1242.0, 375.0
#: Scene of the two frames (metres, camera frame: x right, y down, z forward).
CAMERA_HEIGHT_M = 1.65
WALL_Z_M = 30.0
SKY_Y_M = -4.0  # the wall ends 5.65 m above the road; sky above
EGO_FORWARD_M = 0.8
BOX = {"x": (-4.0, -1.5), "y": (-0.2, CAMERA_HEIGHT_M), "z": 11.0}
BOX_MOTION_X_M = 0.4

#: Tolerances: absolute for the maps (disparity as a width fraction, scene flow in metres, lookup
#: displacement in 1/8-grid pixels), relative for the gradient norms. Measured on AMD EPYC (avx2
#: host), largest deviation from the stored values over the avx2 and baseline kernel copies and
#: RAFT_MSF_REFERENCE=1: disp 7.4e-8, sf 6.0e-8, lookup 2.3e-6, gradient norms 5.5e-8 relative; the
#: frozen inference snapshot (raft_msf.model.optimize): disp 2.2e-7, sf 7.5e-8, lookup 5.7e-6. The
#: smallest deviations of 13 planted one-line bugs of the recurrence (lookup without the current
#: scene flow, lookup at the unmoved grid, K not scaled to 1/8, sf_update_scale ignored, sigmoid
#: dropped, the update block fed the fraction instead of the logit, ...): disp 4.8e-4, sf 4.0e-3,
#: lookup 0.045; those that change gradients only (mask head, init head or states not detached /
#: detached): gradient norms 0.054 relative. Each tolerance sits about 50x above the measured
#: spread and 50x below the smallest change of a planted bug (tests/mutation/mutants.yaml plants them).
TOLERANCES = {"disp": 1e-5, "sf": 1e-5, "lookup": 2e-4, "grad_rel": 1e-3}


# ---- the input ---------------------------------------------------------------------------------
def intrinsics() -> np.ndarray:
    sx, sy = WIDTH / KITTI_W, HEIGHT / KITTI_H
    return np.array([[KITTI_F * sx, 0.0, KITTI_CX * sx], [0.0, KITTI_F * sy, KITTI_CY * sy], [0.0, 0.0, 1.0]])


def _texture(a: np.ndarray, b: np.ndarray, seed: int) -> np.ndarray:
    """(..., 3) colours in [0, 1]: a few seeded sinusoids of two surface coordinates (metres)."""
    rng = np.random.default_rng(seed)
    out = np.zeros(a.shape + (3,))
    for _ in range(6):
        fa, fb = rng.uniform(0.3, 3.0, 2) * rng.choice([-1, 1], 2)
        phase = rng.uniform(0, 2 * np.pi)
        out += rng.uniform(0.2, 1.0, 3) * (0.5 + 0.5 * np.sin(fa * a + fb * b + phase))[..., None]
    return out / out.max()


def render(ego_z: float, box_dx: float) -> np.ndarray:
    """(H, W, 3) image of a textured road, a far wall and a box, seen from (0, 0, ego_z)."""
    K = intrinsics()
    v, u = np.meshgrid(np.arange(HEIGHT, dtype=np.float64), np.arange(WIDTH, dtype=np.float64), indexing="ij")
    rays = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], axis=-1)
    t_wall = (WALL_Z_M - ego_z) / rays[..., 2]
    t_ground = np.where(rays[..., 1] > 1e-6, CAMERA_HEIGHT_M / np.maximum(rays[..., 1], 1e-6), np.inf)
    t_box = (BOX["z"] - ego_z) / rays[..., 2]
    hit_box = t_box * rays[..., 0]
    hit_box_y = t_box * rays[..., 1]
    in_box = ((hit_box >= BOX["x"][0] + box_dx) & (hit_box <= BOX["x"][1] + box_dx)
              & (hit_box_y >= BOX["y"][0]) & (hit_box_y <= BOX["y"][1]))
    t = np.minimum(t_wall, t_ground)
    points = t[..., None] * rays
    sky = np.stack([0.55 + 0.3 * v / HEIGHT, 0.7 + 0.2 * v / HEIGHT, np.full_like(v, 0.95)], axis=-1)
    wall = np.where((points[..., 1] < SKY_Y_M)[..., None], sky, _texture(points[..., 0], points[..., 1], seed=2))
    image = np.where((t_ground < t_wall)[..., None],
                     _texture(points[..., 0], points[..., 2] + ego_z, seed=1),  # road: (x, z)
                     wall)  # wall: (x, y)
    box_points = t_box[..., None] * rays
    box_colour = _texture(box_points[..., 0] - box_dx, box_points[..., 1], seed=3)  # moves with the box
    image = np.where((in_box & (t_box < t))[..., None], box_colour, image)
    return image.astype(np.float32)


def inputs():
    """(img1, img2, K) tensors: frame 2 after the camera moved forward and the box moved right."""
    img1 = torch.from_numpy(render(0.0, 0.0)).permute(2, 0, 1)[None].contiguous()
    img2 = torch.from_numpy(render(EGO_FORWARD_M, BOX_MOTION_X_M)).permute(2, 0, 1)[None].contiguous()
    return img1, img2, torch.from_numpy(intrinsics()).float()[None]


def build_model() -> RAFTMSF:
    config = load_config("small")
    values = {**config.to_dict(), **MODEL_OVERRIDES}
    torch.manual_seed(MODEL_SEED)
    return RAFTMSF(**values).eval()


def pixels(height: int, width: int, seed: int) -> np.ndarray:
    """(NUM_PIXELS, 2) fixed (row, column) positions."""
    rng = np.random.default_rng(seed)
    flat = rng.choice(height * width, size=NUM_PIXELS, replace=False)
    return np.stack([flat // width, flat % width], axis=1)


# ---- the recording -----------------------------------------------------------------------------
def _recording_corr_block(log: List[torch.Tensor]):
    base = raft_msf_module.CorrBlock

    class RecordingCorrBlock(base):
        def __call__(self, coords, *args, **kwargs):
            log.append(coords.detach().clone())
            return super().__call__(coords, *args, **kwargs)

    return RecordingCorrBlock


def _map_summary(x: torch.Tensor, where: np.ndarray) -> Dict[str, Any]:
    """x: (1, C, H, W) -> values at ``where`` (N, C), per-channel mean and mean |x|."""
    x = x[0].double()
    rows, cols = torch.from_numpy(where[:, 0]), torch.from_numpy(where[:, 1])
    return {"at": x[:, rows, cols].T.tolist(), "mean": x.mean(dim=(1, 2)).tolist(),
            "abs_mean": x.abs().mean(dim=(1, 2)).tolist()}


#: Parameter groups whose gradient norms are pinned (prefixes of RAFTMSF's state-dict names). The
#: encoders are left out (frozen in the gradient pass): their backward would triple the test's time.
GRAD_GROUPS = ("disp_init_head.", "update_block.encoder.", "update_block.gru.", "update_block.disp_head.",
               "update_block.sf_head.", "update_block.mask.")


def compute_summary(monkeypatch=None) -> Dict[str, Any]:
    """Run the model on the fixed input; the summaries of the module docstring."""
    img1, img2, K = inputs()
    model = build_model()
    log: List[torch.Tensor] = []
    recorder = _recording_corr_block(log)
    if monkeypatch is not None:
        monkeypatch.setattr(raft_msf_module, "CorrBlock", recorder)
    else:
        raft_msf_module.CorrBlock, saved = recorder, raft_msf_module.CorrBlock
    try:
        with torch.no_grad():
            out = model(img1, img2, K)
        lookups = list(log)
        log.clear()
        # gradients: a fixed weighting of every iteration's disparity and scene flow
        g = torch.Generator().manual_seed(PIXEL_SEED)
        w_disp = torch.randn(1, 1, HEIGHT, WIDTH, generator=g)
        w_sf = torch.randn(1, 3, HEIGHT, WIDTH, generator=g)
        for p in [*model.fnet.parameters(), *model.cnet.parameters()]:
            p.requires_grad_(False)
        grad_out = model(img1, img2, K)
        loss = sum((w_disp * d).mean() * 100.0 + (w_sf * s).mean() for d, s in zip(grad_out.disp, grad_out.sf))
        loss.backward()
    finally:
        if monkeypatch is None:
            raft_msf_module.CorrBlock = saved
    full, grid = pixels(HEIGHT, WIDTH, PIXEL_SEED), pixels(HEIGHT // 8, WIDTH // 8, PIXEL_SEED + 1)
    h8, w8 = HEIGHT // 8, WIDTH // 8
    ys, xs = torch.meshgrid(torch.arange(h8, dtype=torch.float32), torch.arange(w8, dtype=torch.float32), indexing="ij")
    base = torch.stack([xs, ys])[None]
    grads: Dict[str, float] = {}
    for group in GRAD_GROUPS:
        squares = [float(p.grad.double().pow(2).sum()) for n, p in model.named_parameters()
                   if n.startswith(group) and p.grad is not None]
        grads[group] = math.sqrt(sum(squares)) if squares else 0.0
    return {
        "command": REGENERATE,
        "torch": torch.__version__,
        "model_overrides": MODEL_OVERRIDES,
        "input_size": [HEIGHT, WIDTH],
        "pixels": full.tolist(),
        "pixels_1_8": grid.tolist(),
        "iterations": [
            {"disp": _map_summary(d, full), "sf": _map_summary(s, full), "lookup": _map_summary(c - base, grid)}
            for d, s, c in zip(out.disp, out.sf, lookups)
        ],
        "num_lookups": len(lookups),
        "grad_out_matches": max(float((a.detach() - b).abs().max()) for a, b in zip(grad_out.disp, out.disp)),
        "grad_norms": grads,
    }


# ---- the test ----------------------------------------------------------------------------------
def _compare(name: str, got, expected, atol: float, problems: List[str]) -> None:
    g, e = np.asarray(got, dtype=np.float64), np.asarray(expected, dtype=np.float64)
    if g.shape != e.shape:
        problems.append(f"{name}: shape {g.shape} != stored {e.shape}")
        return
    err = np.abs(g - e)
    if not (err <= atol).all():
        i = np.unravel_index(np.argmax(err), err.shape)
        problems.append(f"{name}: max |diff| {err.max():.3g} > {atol:g} at {tuple(int(k) for k in i)} "
                        f"(got {g[i]:.7g}, stored {e[i]:.7g})")


def check_against(stored: Dict[str, Any], got: Dict[str, Any]) -> List[str]:
    """Every deviation beyond TOLERANCES, one line each (empty: the run matches)."""
    problems: List[str] = []
    if got["num_lookups"] != stored["num_lookups"]:
        problems.append(f"{got['num_lookups']} correlation lookups, stored {stored['num_lookups']}")
    if len(got["iterations"]) != len(stored["iterations"]):
        problems.append(f"{len(got['iterations'])} iterations, stored {len(stored['iterations'])}")
    for i, (g, e) in enumerate(zip(got["iterations"], stored["iterations"])):
        for kind in ("disp", "sf", "lookup"):
            for part in ("at", "mean", "abs_mean"):
                _compare(f"iteration {i} {kind} {part}", g[kind][part], e[kind][part], TOLERANCES[kind], problems)
    for group, expected in stored["grad_norms"].items():
        value = got["grad_norms"].get(group, float("nan"))
        if not abs(value - expected) <= TOLERANCES["grad_rel"] * abs(expected):
            problems.append(f"gradient norm of {group}: {value:.7g}, stored {expected:.7g}")
    return problems


@pytest.fixture(scope="module")
def stored() -> Dict[str, Any]:
    if not GOLDEN_PATH.is_file():
        pytest.fail(f"{GOLDEN_PATH} is missing: run {REGENERATE}")
    return json.loads(GOLDEN_PATH.read_text())


def test_input_is_a_plausible_road_scene():
    img1, img2, K = inputs()
    assert img1.shape == (1, 3, HEIGHT, WIDTH) and img1.min() >= 0 and img1.max() <= 1
    assert float((img1 - img2).abs().mean()) > 0.05  # the frames differ: there is motion to find
    assert float(img1.std()) > 0.1  # textured


def test_recurrence_matches_the_golden_values(stored, monkeypatch):
    got = compute_summary(monkeypatch)
    assert stored["input_size"] == [HEIGHT, WIDTH] and stored["model_overrides"] == MODEL_OVERRIDES, (
        f"the stored values are for another setup: run {REGENERATE}")
    assert got["grad_out_matches"] < TOLERANCES["disp"]  # autograd on or off: the same forward values
    problems = check_against(stored, got)
    assert not problems, "\n".join(problems[:20] + [f"({len(problems)} deviations; if the change is deliberate, run "
                                                    f"{REGENERATE})"])
