"""Camera geometry on hand-computed cases (float32 and float64)."""

import math

import pytest
import torch

from raft_msf import geometry as g

DTYPES = [torch.float32, torch.float64]


def make_K(fx=100.0, fy=90.0, cx=20.0, cy=10.0, batch=1, dtype=torch.float64):
    K = torch.tensor([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]], dtype=dtype)
    return K.expand(batch, 3, 3).contiguous()


@pytest.mark.parametrize("dtype", DTYPES)
def test_disp_depth_round_trip(dtype):
    K = make_K(dtype=dtype)
    depth = torch.tensor([2.0, 10.0, 50.0], dtype=dtype).view(1, 1, 1, 3).expand(1, 1, 4, 3)
    disp = g.depth_to_disp(depth, K)
    # d = f b / (Z W): Z = 10 m, f = 100, b = 0.54, W = 3 -> 0.54 * 100 / 30
    assert disp[0, 0, 0, 1].item() == pytest.approx(100 * 0.54 / (10 * 3), rel=1e-6)
    torch.testing.assert_close(g.disp_to_depth(disp, K), depth)


def test_depth_is_clamped():
    K = make_K()
    disp = torch.tensor([0.0, 1e9, -1.0], dtype=torch.float64).view(1, 1, 1, 3)
    depth = g.disp_to_depth(disp, K)
    assert depth.tolist()[0][0][0] == [g.MAX_DEPTH_M, g.MIN_DEPTH_M, g.MIN_DEPTH_M]


@pytest.mark.parametrize("dtype", DTYPES)
def test_backproject_then_project_is_identity(dtype):
    K = make_K(batch=2, dtype=dtype)
    depth = torch.rand(2, 1, 5, 7, dtype=dtype) * 20 + 1
    coords = g.project(g.backproject(depth, K), K)
    grid = g.pixel_grid(2, 5, 7, depth)[:, :2]
    torch.testing.assert_close(coords, grid, atol=1e-4 if dtype == torch.float32 else 1e-10, rtol=0)


def test_backproject_hand_computed():
    K = make_K(fx=100.0, fy=50.0, cx=2.0, cy=1.0)
    depth = torch.full((1, 1, 3, 4), 10.0, dtype=torch.float64)
    points = g.backproject(depth, K)
    # pixel (u=3, v=0): X = Z (u - cx)/fx = 10 * 1 / 100, Y = 10 * (0 - 1) / 50
    assert points[0, :, 0, 3].tolist() == pytest.approx([0.1, -0.2, 10.0])


def test_pure_x_translation_changes_flow_not_disparity():
    K = make_K(fx=100.0, fy=100.0, cx=10.0, cy=5.0)
    width = 21
    depth = torch.full((1, 1, 11, width), 10.0, dtype=torch.float64)
    disp = g.depth_to_disp(depth, K)
    sf = torch.zeros(1, 3, 11, width, dtype=torch.float64)
    sf[:, 0] = 0.5  # half a metre to the right at 10 m -> fx * 0.5 / 10 = 5 px
    flow = g.scene_flow_to_optical_flow(disp, sf, K)
    torch.testing.assert_close(flow[:, 0], torch.full_like(flow[:, 0], 5.0))
    torch.testing.assert_close(flow[:, 1], torch.zeros_like(flow[:, 1]))
    disp2_px, _ = g.disp_after_scene_flow(disp, sf, K)
    torch.testing.assert_close(disp2_px, disp * width)


def test_forward_z_motion_disparity_change():
    K = make_K(fx=100.0, fy=100.0, cx=10.0, cy=5.0)
    depth = torch.full((1, 1, 3, 4), 10.0, dtype=torch.float64)
    disp = g.depth_to_disp(depth, K)
    sf = torch.zeros(1, 3, 3, 4, dtype=torch.float64)
    sf[:, 2] = -5.0  # the point comes 5 m closer: disparity doubles
    disp2_px, depth1 = g.disp_after_scene_flow(disp, sf, K)
    torch.testing.assert_close(disp2_px, 2 * disp * 4)
    torch.testing.assert_close(depth1, depth)


def test_intrinsics_scale_crop_flip():
    K = make_K(fx=100.0, fy=90.0, cx=20.0, cy=10.0)
    scaled = g.scale_intrinsics(K, 0.5, 0.25)
    assert scaled[0].tolist() == [[50.0, 0.0, 10.0], [0.0, 22.5, 2.5], [0.0, 0.0, 1.0]]
    cropped = g.crop_intrinsics(K, 5, 3)
    assert cropped[0, 0, 2].item() == 15.0 and cropped[0, 1, 2].item() == 7.0
    flipped = g.flip_intrinsics(K, width=41)
    assert flipped[0, 0, 2].item() == 20.0  # the centre column of a 41-wide image maps to itself
    assert K[0, 0, 2].item() == 20.0  # inputs are not modified


def test_flip_intrinsics_mirrors_projection():
    K = make_K(fx=80.0, fy=80.0, cx=13.0, cy=6.0)
    width = 32
    point = torch.tensor([[1.0], [0.5], [8.0]], dtype=torch.float64).view(1, 3, 1, 1)
    u = g.project(point, K)[0, 0, 0, 0].item()
    mirrored = point.clone()
    mirrored[:, 0] = -mirrored[:, 0]
    u_flipped = g.project(mirrored, g.flip_intrinsics(K, width))[0, 0, 0, 0].item()
    assert u_flipped == pytest.approx(width - 1 - u)


def test_flip_intrinsics_release_convention():
    """The release's flip (augmentations.py: k_flip[:, 0, 2] = W - k[:, 0, 2]); the default stays W - 1 - c_x."""
    K = torch.stack([make_K(fx=70.0, fy=60.0, cx=cx, cy=9.5)[0] for cx in (13.25, 30.0)])
    width = 48
    release = K.clone()
    release[:, 0, 2] = width - K[:, 0, 2]
    assert torch.equal(g.flip_intrinsics(K, width, convention="release"), release)
    pixel = K.clone()
    pixel[:, 0, 2] = (width - 1) - K[:, 0, 2]
    assert torch.equal(g.flip_intrinsics(K, width), pixel)
    assert torch.equal(g.flip_intrinsics(K, width, "pixel"), pixel)
    with pytest.raises(ValueError, match="convention must be one of pixel, release, got 'W'"):
        g.flip_intrinsics(K, width, "W")


def test_check_intrinsics_errors():
    with pytest.raises(ValueError, match=r"K must be a \(B, 3, 3\) intrinsics tensor, got shape \(3, 3\)"):
        g.check_intrinsics(torch.eye(3))
    bad = make_K(fx=-1.0)
    with pytest.raises(ValueError, match="positive focal lengths"):
        g.check_intrinsics(bad)
    g.check_intrinsics(make_K())


def test_device_and_dtype_follow_input():
    depth = torch.ones(1, 1, 2, 3, dtype=torch.float32)
    points = g.backproject(depth, make_K(dtype=torch.float64))
    assert points.dtype == torch.float32 and not math.isnan(points.sum().item())


@pytest.mark.parametrize("factor", [2, 4])
def test_pool_intrinsics_match_average_pooling(factor):
    # Average pooling of the fine pixel coordinates gives the fine position of each coarse pixel
    # centre; the coarse intrinsics must send a 3-D point to the coarse pixel at that position.
    H, W = 8, 16
    K = torch.tensor([[[20.0, 0.3, 7.2], [0.0, 18.0, 3.9], [0.0, 0.0, 1.0]]], dtype=torch.float64)
    Kc = g.pool_intrinsics(K, factor)
    v, u = torch.meshgrid(torch.arange(H, dtype=torch.float64), torch.arange(W, dtype=torch.float64), indexing="ij")
    fine_u = torch.nn.functional.avg_pool2d(u[None, None], factor)[0, 0]
    fine_v = torch.nn.functional.avg_pool2d(v[None, None], factor)[0, 0]
    vc, uc = torch.meshgrid(torch.arange(H // factor, dtype=torch.float64),
                            torch.arange(W // factor, dtype=torch.float64), indexing="ij")
    ones = torch.ones_like(uc)
    rays_coarse = torch.linalg.solve(Kc[0], torch.stack([uc, vc, ones]).reshape(3, -1))
    rays_fine = torch.linalg.solve(K[0], torch.stack([fine_u, fine_v, ones]).reshape(3, -1))
    torch.testing.assert_close(rays_coarse, rays_fine)
    torch.testing.assert_close(g.pool_intrinsics(K, 1), K)
