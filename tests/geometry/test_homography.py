"""Plane-sweep warps (Kornia's ``warp_perspective``, the reference, and Kornia's ``remap`` over stacked planes,
the sweep's path) against an explicit float64 back-project / transform / project of every pixel (no Kornia),
against each other, with Kornia ``PinholeCamera`` s or (K, E) tensors, and by gradcheck."""

import numpy as np
import pytest
import torch
from _compare import bilinear_at
from kornia.geometry.transform import warp_perspective

from rmvsnet.geometry import (
    plane_sweep_homographies,
    remap_to_planes,
    to_pinhole_camera,
    warp_to_plane,
    warp_to_planes,
)
from rmvsnet.geometry.homography import homography_source_coords


def _bruteforce_coords(K_ref, E_ref, K_src, E_src, d, H, W):
    Kr, Ks = K_ref[0].numpy(), K_src[0].numpy()
    Er, Es = E_ref[0].numpy(), E_src[0].numpy()
    out = np.zeros((H, W, 2))
    for v in range(H):
        for u in range(W):
            x_cam = d * np.linalg.inv(Kr) @ np.array([u, v, 1.0])  # point on the plane z = d
            X = np.linalg.inv(Er) @ np.append(x_cam, 1.0)
            xs = (Es @ X)[:3]
            q = Ks @ xs
            out[v, u] = q[:2] / q[2]
    return out


def test_homography_coords_match_bruteforce_reprojection(two_cameras):
    K_ref, E_ref, K_src, E_src = two_cameras
    H, W = 12, 16
    depths = torch.tensor([[3.7, 5.0, 6.4]], dtype=torch.float64)
    coords, w = homography_source_coords(plane_sweep_homographies(K_ref, E_ref, K_src, E_src, depths), H, W)
    for i, d in enumerate(depths[0].tolist()):
        want = _bruteforce_coords(K_ref, E_ref, K_src, E_src, d, H, W)
        assert np.abs(coords[0, i].numpy() - want).max() < 1e-6
    assert (w > 0).all()


def test_batched_and_single_depth_warps_agree(two_cameras):
    K_ref, E_ref, K_src, E_src = (t.float() for t in two_cameras)
    src = torch.rand(1, 4, 48, 64)
    depths = torch.tensor([[4.0, 4.5, 5.0, 6.0]])
    vol, mask = warp_to_planes(src, K_ref, E_ref, K_src, E_src, depths)
    assert vol.shape == (1, 4, 4, 48, 64) and mask.shape == (1, 4, 48, 64)
    # two float32 code paths: masks may differ only on the border (sample coordinates within rounding of
    # the image edge); where both are valid the values agree to the coordinates' float32 rounding
    # (~1e-5 px at 64 px) times the texture's gradient (up to 1 per px for uniform noise): 1e-4
    for i in range(4):
        one, m1 = warp_to_plane(src, K_ref, E_ref, K_src, E_src, depths[:, i])
        both = m1 & mask[:, i]
        diff = (one - vol[:, :, i]).abs().amax(1)[both].max().item()
        flipped = (m1 != mask[:, i]).float().mean().item()
        print(f"plane {i}: max |single - batched| = {diff:.2e}, mask disagreement {flipped:.2e}")
        assert diff < 1e-4 and flipped <= 1e-3
    # out-of-view samples are exactly zero
    assert (vol.abs().sum(1)[~mask] == 0).all()
    assert 0.2 < mask.float().mean() < 1.0


def test_matches_kornia_warp_perspective(two_cameras):
    K_ref, E_ref, K_src, E_src = two_cameras
    src = torch.rand(1, 3, 48, 64, dtype=torch.float64)
    d = torch.tensor([5.0], dtype=torch.float64)
    ours, mask = warp_to_plane(src, K_ref, E_ref, K_src, E_src, d)
    Hm = plane_sweep_homographies(K_ref, E_ref, K_src, E_src, d[:, None])[:, 0]
    theirs = warp_perspective(src, torch.linalg.inv(Hm), (48, 64), align_corners=True)
    assert torch.allclose(ours[:, :, mask[0]], theirs[:, :, mask[0]], atol=1e-9)


def test_warp_samples_the_source_pixel_it_projects_to(two_cameras):
    K_ref, E_ref, K_src, E_src = two_cameras
    H, W = 48, 64
    yy, xx = torch.meshgrid(torch.arange(H, dtype=torch.float64), torch.arange(W, dtype=torch.float64), indexing="ij")
    src = torch.stack([xx, yy])[None]  # source "features" = their own pixel coordinates
    d = 5.2
    out, mask = warp_to_plane(src, K_ref, E_ref, K_src, E_src, torch.tensor([d], dtype=torch.float64))
    want = _bruteforce_coords(K_ref, E_ref, K_src, E_src, d, H, W)  # bilinear of a linear ramp is exact
    got = out[0].permute(1, 2, 0).numpy()
    assert np.abs(got[mask[0].numpy()] - want[mask[0].numpy()]).max() < 1e-6




@pytest.mark.parametrize("warp", [warp_to_planes, remap_to_planes], ids=["warp_perspective", "remap"])
@pytest.mark.parametrize("cameras", ["pinhole", "tensors"])
def test_warps_match_bruteforce_projection_and_sampling(two_cameras, warp, cameras):
    """Random features (not a ramp: the sampling itself is checked), 2 planes, a source of another size."""
    K_ref, E_ref, K_src, E_src = two_cameras
    H, W, Hs, Ws = 12, 16, 10, 14
    g = torch.Generator().manual_seed(0)
    src = torch.rand(1, 3, Hs, Ws, generator=g, dtype=torch.float64)
    K_ref, K_src = K_ref.clone(), K_src.clone()
    K_ref[:, :2] /= 4
    K_src[:, :2] /= 4
    depths = torch.tensor([[4.6, 5.4]], dtype=torch.float64)
    args = ((to_pinhole_camera(K_ref, E_ref, H, W), to_pinhole_camera(K_src, E_src, Hs, Ws))
            if cameras == "pinhole" else (K_ref, E_ref, K_src, E_src))
    out, mask = warp(src, *args, depths, out_size=(H, W))
    assert out.shape == (1, 3, 2, H, W) and mask.shape == (1, 2, H, W)
    worst = 0.0
    for i, d in enumerate(depths[0].tolist()):
        uv = _bruteforce_coords(K_ref, E_ref, K_src, E_src, d, H, W)
        for y in range(H):
            for x in range(W):
                u, v = uv[y, x]
                inside = 0 <= u <= Ws - 1 and 0 <= v <= Hs - 1
                assert bool(mask[0, i, y, x]) == inside
                want = bilinear_at(src[0].numpy(), u, v) if inside else np.zeros(3)
                worst = max(worst, float(np.abs(out[0, :, i, y, x].numpy() - want).max()))
    print(f"{warp.__name__} ({cameras}) vs float64 brute force: max |diff| {worst:.1e}")
    assert worst < 1e-9
    assert 0.2 < mask.float().mean() < 1.0


def test_remap_sweep_matches_warp_perspective_in_float32(two_cameras):
    """The sweep's warp against the reference, float32, 8 planes of 32 channels: equal masks but for samples
    within rounding of the source's edge, values to the coordinates' float32 rounding (warp_perspective
    normalises and inverts H in float32: up to ~1e-5 px at 64 px) times the noise's gradient (≤ 1 per px):
    1e-4 (measured 1.8e-5)."""
    K_ref, E_ref, K_src, E_src = (t.float() for t in two_cameras)
    src = torch.rand(1, 32, 48, 64, generator=torch.Generator().manual_seed(1))
    depths = torch.linspace(4.0, 6.5, 8)[None]
    a, ma = remap_to_planes(src, K_ref, E_ref, K_src, E_src, depths)
    b, mb = warp_to_planes(src, K_ref, E_ref, K_src, E_src, depths)
    assert (ma == mb).all()
    diff = (a - b).abs().max().item()
    print(f"remap_to_planes vs warp_to_planes, float32: max |diff| {diff:.1e}")
    assert diff < 1e-4
    assert (a.abs().sum(1)[~ma] == 0).all()


@pytest.mark.parametrize("warp", [warp_to_planes, remap_to_planes], ids=["warp_perspective", "remap"])
def test_gradcheck_wrt_features_depths_and_intrinsics(two_cameras, warp):
    K_ref, E_ref, K_src, E_src = two_cameras
    src = torch.rand(1, 2, 6, 8, dtype=torch.float64, requires_grad=True)
    depths = torch.tensor([[4.9, 5.3]], dtype=torch.float64, requires_grad=True)
    K_ref, K_src = K_ref.clone(), K_src.clone()
    K_ref[:, :2] /= 8
    K_src[:, :2] /= 8  # keep most samples inside the tiny image
    K_src.requires_grad_(True)

    def f(x, d, k):
        return warp(x, to_pinhole_camera(K_ref, E_ref), to_pinhole_camera(k, E_src), d)[0]

    assert torch.autograd.gradcheck(f, (src, depths, K_src), atol=1e-6)
