"""Fixtures for the model tests: a textured slanted plane rendered analytically into a small rig."""

from __future__ import annotations

import math
from dataclasses import dataclass

import pytest
import torch


def look_at(center: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """World→camera (4, 4) of a camera at ``center`` looking at ``target`` (y down, float64)."""
    z = target - center
    z = z / z.norm()
    up = torch.tensor([0.0, -1.0, 0.0], dtype=torch.float64)
    x = torch.linalg.cross(up, z)
    x = x / x.norm()
    y = torch.linalg.cross(z, x)
    R = torch.stack([x, y, z])
    E = torch.eye(4, dtype=torch.float64)
    E[:3, :3] = R
    E[:3, 3] = -R @ center
    return E


@dataclass
class PlaneScene:
    images: torch.Tensor  # (1, N, 3, H, W) float64 in [0, 1]
    K: torch.Tensor  # (1, N, 3, 3)
    E: torch.Tensor  # (1, N, 4, 4)
    depth: torch.Tensor  # (1, H, W) GT z-depth of the reference view
    depth_min: float
    depth_max: float


def render_plane_scene(
    num_views: int = 4, height: int = 64, width: int = 80, seed: int = 0, baseline: float = 0.6
) -> PlaneScene:
    """Render a slanted textured plane by inverse mapping: per pixel, intersect the ray with the plane
    analytically and colour it with a smooth random function (sum of sinusoids) of the 3D point."""
    g = torch.Generator().manual_seed(seed)
    f64 = torch.float64
    normal = torch.tensor([0.25, -0.2, -1.0], dtype=f64)
    normal = normal / normal.norm()
    anchor = torch.tensor([0.0, 0.0, 5.0], dtype=f64)  # a point of the plane, on the reference axis
    offset = normal @ anchor
    K = torch.tensor([[70.0, 0, (width - 1) / 2], [0, 70.0, (height - 1) / 2], [0, 0, 1]], dtype=f64)
    centers = [torch.zeros(3, dtype=f64)]
    for k in range(num_views - 1):
        a = 2 * math.pi * k / max(1, num_views - 1)
        centers.append(torch.tensor([baseline * math.cos(a), baseline * math.sin(a), 0.0], dtype=f64))
    Es = [look_at(c, anchor) for c in centers]
    freqs = torch.randn(24, 3, generator=g, dtype=f64) * 6.0
    phases = torch.rand(24, 3, generator=g, dtype=f64) * 2 * math.pi
    amps = torch.rand(24, 3, generator=g, dtype=f64)
    v, u = torch.meshgrid(torch.arange(height, dtype=f64), torch.arange(width, dtype=f64), indexing="ij")
    pix = torch.stack([u, v, torch.ones_like(u)], -1).reshape(-1, 3)  # (HW, 3)
    images, depth = [], None
    for E in Es:
        R, t = E[:3, :3], E[:3, 3]
        center = -R.T @ t
        rays = (pix @ torch.linalg.inv(K).T) @ R  # world directions (rows of R^T applied)
        s = (offset - normal @ center) / (rays @ normal)
        X = center + s[:, None] * rays  # (HW, 3) points on the plane
        tex = (torch.sin(X @ freqs.T + phases[:, 0]) * amps[:, 0]).sum(-1, keepdim=True)  # (HW, 1)
        col = torch.stack([(torch.sin(X @ freqs.T + phases[:, c]) * amps[:, c]).sum(-1) for c in range(3)], -1)
        img = torch.sigmoid(0.6 * col + 0.4 * tex)
        images.append(img.reshape(height, width, 3).permute(2, 0, 1))
        if depth is None:
            depth = ((X @ R.T) + t)[:, 2].reshape(height, width)
    assert depth is not None
    return PlaneScene(
        images=torch.stack(images)[None],
        K=K.expand(1, num_views, 3, 3).clone(),
        E=torch.stack(Es)[None],
        depth=depth[None],
        depth_min=float(depth.min()) * 0.85,
        depth_max=float(depth.max()) * 1.15,
    )


@pytest.fixture(scope="session")
def plane_scene() -> PlaneScene:
    return render_plane_scene()


@pytest.fixture(autouse=True, scope="module")
def single_thread():
    """The model tests are tiny: one intra-op thread is fastest, and on a shared 2-core machine more
    threads spin against other processes (a 1 s sweep took 5–16 s with 2 threads under load)."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)
