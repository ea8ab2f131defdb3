"""Camera helpers for tests (a module of its own: ``from conftest import`` would find whichever
conftest.py pytest loaded last)."""

import numpy as np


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
