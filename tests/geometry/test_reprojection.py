import numpy as np
import torch

from rmvsnet.geometry import depth_to_points, geometric_consistency, reproject_depth


def _sphere_depth(K, E, H, W, center=(0.0, 0.0, 0.0), radius=1.5):
    """Exact z-depth of a sphere by ray casting in float64 (0 = miss)."""
    Kinv = np.linalg.inv(K)
    R, t = E[:3, :3], E[:3, 3]
    c_cam = R @ np.asarray(center) + t
    depth = np.zeros((H, W))
    for v in range(H):
        for u in range(W):
            r = Kinv @ np.array([u, v, 1.0])  # ray with z = 1
            a, b, c = r @ r, -2 * r @ c_cam, c_cam @ c_cam - radius**2
            disc = b * b - 4 * a * c
            if disc >= 0:
                depth[v, u] = (-b - np.sqrt(disc)) / (2 * a)
    return depth


def test_depth_to_points_bruteforce(two_cameras):
    K, E, _, _ = two_cameras
    d = torch.rand(1, 5, 6, dtype=torch.float64) + 4
    pts = depth_to_points(d, K, E)[0].numpy()
    Einv = np.linalg.inv(E[0].numpy())
    for v in range(5):
        for u in range(6):
            x = d[0, v, u].item() * np.linalg.inv(K[0].numpy()) @ np.array([u, v, 1.0])
            assert np.allclose(pts[v, u], (Einv @ np.append(x, 1))[:3], atol=1e-12)


def test_geometric_consistency_of_exact_sphere_depths(two_cameras):
    K, E_ref, _, E_src = two_cameras
    H, W = 48, 64
    d_ref = torch.from_numpy(_sphere_depth(K[0].numpy(), E_ref[0].numpy(), H, W))[None]
    d_src = torch.from_numpy(_sphere_depth(K[0].numpy(), E_src[0].numpy(), H, W))[None]
    mask, z_back, err_px, err_rel = geometric_consistency(d_ref, K, E_ref, d_src, K, E_src)
    seen = d_ref > 0
    # pixels whose reprojection lands well inside the source's sphere silhouette are consistent
    uv, z = reproject_depth(d_ref, K, E_ref, K, E_src)
    frac = mask[seen].double().mean().item()
    assert frac > 0.6, frac
    assert err_px[mask].max() < 1.0 and err_rel[mask].max() < 0.01
    # where consistent, the reprojected depth is close to the reference depth
    assert torch.allclose(z_back[mask], d_ref[mask], rtol=0.01)
    # a 5 % wrong source depth map is inconsistent nearly everywhere
    bad, *_ = geometric_consistency(d_ref, K, E_ref, d_src * 1.05, K, E_src)
    assert bad[seen].double().mean().item() < 0.05
    assert z.shape == (1, H, W) and uv.shape == (1, H, W, 2)


def test_reprojection_accepts_pinhole_cameras():
    """depth_to_points / reproject_depth / geometric_consistency / num_depth_from_resolution with Kornia
    PinholeCameras give the tensors' values."""
    from rmvsnet.geometry import num_depth_from_resolution, to_pinhole_camera

    K = torch.tensor([[[20.0, 0, 7.5], [0, 20.0, 5.5], [0, 0, 1]]], dtype=torch.float64)
    E_ref = torch.eye(4, dtype=torch.float64)[None]
    E_src = E_ref.clone()
    E_src[0, 0, 3] = -0.2
    d = 2.0 + torch.rand(1, 12, 16, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    ref, src = to_pinhole_camera(K, E_ref), to_pinhole_camera(K, E_src)
    assert torch.allclose(depth_to_points(d, ref), depth_to_points(d, K, E_ref), atol=1e-12)
    for a, b in zip(reproject_depth(d, ref, src), reproject_depth(d, K, E_ref, K, E_src), strict=True):
        assert torch.allclose(a, b, atol=1e-12)
    cam = geometric_consistency(d, ref, d, src, 0.5, 0.02)
    ten = geometric_consistency(d, K, E_ref, d, K, E_src, reproj_px=0.5, rel_depth=0.02)
    assert (cam[0] == ten[0]).all() and torch.allclose(cam[1], ten[1], atol=1e-12)
    assert 0 < cam[0].float().mean() < 1  # some pixels pass, some fail
    lo, hi = torch.tensor([1.0], dtype=torch.float64), torch.tensor([3.0], dtype=torch.float64)
    assert num_depth_from_resolution(ref, lo, hi).tolist() == num_depth_from_resolution(K, E_ref, lo, hi).tolist()
