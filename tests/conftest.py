import math

import numpy as np
import pytest
import torch

torch.set_num_threads(max(1, min(2, torch.get_num_threads())))


def look_at(center, target, up=(0.0, -1.0, 0.0)) -> np.ndarray:
    """World→camera extrinsic of a camera at ``center`` looking at ``target`` (y down)."""
    c = np.asarray(center, dtype=np.float64)
    z = np.asarray(target, dtype=np.float64) - c
    z /= np.linalg.norm(z)
    x = np.cross(np.asarray(up, dtype=np.float64), z)
    if np.linalg.norm(x) < 1e-9:
        x = np.cross(np.array([1.0, 0, 0]), z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z])
    E = np.eye(4)
    E[:3, :3] = R
    E[:3, 3] = -R @ c
    return E


@pytest.fixture
def two_cameras():
    """A reference and a source camera (float64 tensors) looking at the origin from ~5 units."""
    K = torch.tensor([[60.0, 0, 31.5], [0, 58.0, 23.5], [0, 0, 1]], dtype=torch.float64)
    E_ref = torch.from_numpy(look_at([0.3, -0.2, -5.0], [0, 0, 0]))
    E_src = torch.from_numpy(look_at([1.2, 0.3, -4.6], [0.1, 0, 0]))
    return K[None], E_ref[None], K[None].clone(), E_src[None]


def rng(seed=0):
    return np.random.default_rng(seed)


__all__ = ["look_at", "math"]
