import numpy as np
import pytest
import torch
from _cameras import look_at

from rmvsnet.geometry import (
    backproject,
    camera_centers,
    from_pinhole_camera,
    intrinsics_crop,
    intrinsics_scale,
    project,
    relative_pose,
    to_pinhole_camera,
)


def test_project_backproject_roundtrip_and_bruteforce():
    g = torch.Generator().manual_seed(0)
    K = torch.tensor([[[500.0, 0.5, 320], [0, 480.0, 240], [0, 0, 1]]], dtype=torch.float64)
    E = torch.from_numpy(look_at([1, 2, -6], [0, 0, 0]))[None]
    pts = torch.randn(1, 50, 3, generator=g, dtype=torch.float64)
    uv, z = project(pts, K, E)
    # brute force: X_cam = R X + t ; u = (K X_cam)_xy / z
    R, t = E[0, :3, :3].numpy(), E[0, :3, 3].numpy()
    for p, u, d in zip(pts[0].numpy(), uv[0].numpy(), z[0].numpy(), strict=True):
        xc = R @ p + t
        q = K[0].numpy() @ xc
        assert np.allclose(q[:2] / q[2], u, atol=1e-9) and abs(xc[2] - d) < 1e-12
    back = backproject(uv, z, K, E)
    assert torch.allclose(back, pts, atol=1e-9)


def test_camera_centers_project_to_depth_zero():
    E = torch.from_numpy(look_at([1, 2, -6], [0, 0, 0]))[None]
    c = camera_centers(E)
    assert torch.allclose(c, torch.tensor([[1.0, 2, -6]], dtype=torch.float64), atol=1e-12)


def test_relative_pose_maps_ref_camera_coords_to_src():
    E1 = torch.from_numpy(look_at([1, 2, -6], [0, 0, 0]))[None]
    E2 = torch.from_numpy(look_at([-2, 0, -5], [0, 1, 0]))[None]
    X = torch.tensor([[0.3, -0.2, 0.5, 1.0]], dtype=torch.float64).T
    T = relative_pose(E1, E2)
    assert torch.allclose(T[0] @ (E1[0] @ X), E2[0] @ X, atol=1e-12)


def test_intrinsics_scale_follows_pixel_centres_and_roundtrips():
    K = torch.tensor([[400.0, 0, 319.5], [0, 410.0, 239.5], [0, 0, 1]], dtype=torch.float64)
    # a 3D point's pixel in the full image maps to s*(u+0.5)-0.5 in the resized image
    X = torch.tensor([[[0.2, -0.1, 3.0]]], dtype=torch.float64)
    E = torch.eye(4, dtype=torch.float64)[None]
    u_full, _ = project(X, K[None], E)
    for s in (0.25, 0.5, 2.0, 1 / 3):
        Ks = intrinsics_scale(K, s)
        u_s, _ = project(X, Ks[None], E)
        assert torch.allclose(u_s, s * (u_full + 0.5) - 0.5, atol=1e-12)
        assert torch.allclose(intrinsics_scale(Ks, 1 / s), K, atol=1e-12)
    # image centre stays the image centre: 640 px wide, centre 319.5 -> 160 px wide, centre 79.5
    assert abs(intrinsics_scale(K, 0.25)[0, 2].item() - 79.5) < 1e-12


def test_intrinsics_crop_shifts_pixels():
    K = torch.tensor([[[400.0, 0, 320], [0, 410.0, 240], [0, 0, 1]]], dtype=torch.float64)
    X = torch.tensor([[[0.2, -0.1, 3.0]]], dtype=torch.float64)
    E = torch.eye(4, dtype=torch.float64)[None]
    u, _ = project(X, K, E)
    uc, _ = project(X, intrinsics_crop(K, 16, 8), E)
    assert torch.allclose(uc, u - torch.tensor([16.0, 8.0], dtype=torch.float64), atol=1e-12)


def test_kornia_pinhole_camera_interop_projects_the_same():
    K = torch.tensor([[[400.0, 0, 320], [0, 410.0, 240], [0, 0, 1]]], dtype=torch.float64)
    E = torch.from_numpy(look_at([1, 2, -6], [0, 0, 0]))[None]
    cam = to_pinhole_camera(K, E, 480, 640)
    pts = torch.tensor([[[0.1, 0.2, 0.3], [-0.5, 0.1, 0.2]]], dtype=torch.float64)
    ours, _ = project(pts, K, E)
    theirs = cam.project(pts[0])
    assert torch.allclose(ours[0], theirs, atol=1e-9)
    K2, E2 = from_pinhole_camera(cam)
    assert torch.allclose(K2, K, atol=1e-12) and torch.allclose(E2, E, atol=1e-12)


def test_geometry_functions_accept_pinhole_cameras():
    """project / backproject / relative_pose take a Kornia PinholeCamera in place of (K, E): same values as
    the tensors, and Kornia's own PinholeCamera.project agrees."""
    K = torch.tensor([[[400.0, 0.3, 320], [0, 410.0, 240], [0, 0, 1]]], dtype=torch.float64)
    E = torch.from_numpy(look_at([1, 2, -6], [0, 0, 0]))[None]
    E2 = torch.from_numpy(look_at([-1, 1, -5], [0.2, 0, 0]))[None]
    cam, cam2 = to_pinhole_camera(K, E, 480, 640), to_pinhole_camera(K, E2, 480, 640)
    pts = torch.tensor([[[0.1, 0.2, 0.3], [-0.5, 0.1, 0.2], [0.4, -0.3, -0.1]]], dtype=torch.float64)
    (uv_t, z_t), (uv_c, z_c) = project(pts, K, E), project(pts, cam)
    assert torch.allclose(uv_c, uv_t, atol=1e-12) and torch.allclose(z_c, z_t, atol=1e-12)
    assert torch.allclose(uv_c[0], cam.project(pts[0]), atol=1e-9)
    back = backproject(uv_c, z_c, cam)
    assert torch.allclose(back, pts, atol=1e-9) and torch.allclose(back, backproject(uv_t, z_t, K, E), atol=1e-12)
    assert torch.allclose(relative_pose(cam, cam2), relative_pose(E, E2), atol=1e-12)
    with pytest.raises(TypeError, match="PinholeCamera"):
        project(pts, "not a camera")
