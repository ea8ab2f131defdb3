"""The torch backend is built on Kornia: ``rmvsnet depth --backend torch`` builds its plane homographies from
Kornia ``PinholeCamera`` s and warps with Kornia's ``remap`` (counted by wrappers that delegate to the real
functions), and the engine's cost of a crop equals a Kornia-free float64 reference (per-pixel back-projection,
transform, projection and bilinear sampling in numpy)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from _compare import bilinear_at
from _rigs import one_thread, ring_rig  # noqa: F401 - one_thread is autouse
from kornia.geometry.camera import PinholeCamera

import rmvsnet.geometry.homography as homography
from rmvsnet.cli import main
from rmvsnet.data.io import read_pfm
from rmvsnet.geometry import depth_hypotheses, intrinsics_scale
from rmvsnet.inference.backends import torch_crop_cost
from rmvsnet.inference.engine import crop_views


def _counting(monkeypatch, owner, name, calls):
    real = getattr(owner, name)

    def wrapper(*args, **kwargs):
        calls[name] = calls.get(name, 0) + 1
        return real(*args, **kwargs)

    monkeypatch.setattr(owner, name, wrapper)


def test_depth_torch_backend_goes_through_kornia_camera_and_warp(tmp_path, capsys, monkeypatch):
    from rmvsnet.data.synthetic import generate_scene

    scene = tmp_path / "ring"
    generate_scene(scene, seed=3, num_views=3, size=(96, 64), kind="ring", num_depth=16)
    calls: dict[str, int] = {}
    _counting(monkeypatch, homography, "remap", calls)  # kornia.geometry.transform.remap, as the sweep calls it
    _counting(monkeypatch, homography, "warp_perspective", calls)
    _counting(monkeypatch, PinholeCamera, "intrinsics_inverse", calls)
    _counting(monkeypatch, PinholeCamera, "__init__", calls)
    out = tmp_path / "out"
    args = ["depth", str(scene), "-o", str(out), "--ref", "0", "--views", "3", "--num-depth", "16", "--no-refine",
            "--backend", "torch", "--device", "cpu", "--threads", "1", "--chunk", "4"]
    assert main(args) == 0, capsys.readouterr().err
    depth = read_pfm(out / "depths" / "00000000_init.pfm")
    print(f"Kornia calls during `rmvsnet depth --backend torch`: {calls}")
    sweeps = math.ceil(16 / 4) * 2  # chunks × sources, one tile
    assert calls.get("remap", 0) >= sweeps
    assert calls.get("intrinsics_inverse", 0) >= sweeps  # each chunk's homographies from the Kornia camera
    assert calls.get("__init__", 0) >= 3  # the crop's cameras
    assert np.isfinite(depth).all() and (depth > 0).mean() > 0.9




def _reference_cost(feats, K, E, depths, crop):
    """Variance over the views of the features each crop pixel sees on each plane: numpy float64, the full
    source maps (no windows), a sample outside a source or behind it counts as 0."""
    N, C, h, w = feats.shape
    y0, y1, x0, x1 = crop
    out = np.zeros((C, len(depths), y1 - y0, x1 - x0))
    Kinv = np.linalg.inv(K[0])
    ref_to_world = np.linalg.inv(E[0])
    for i, d in enumerate(depths):
        for y in range(y0, y1):
            for x in range(x0, x1):
                X = ref_to_world @ np.append(d * Kinv @ np.array([x, y, 1.0]), 1.0)
                vals = [feats[0, :, y, x]]
                for v in range(1, N):
                    q = K[v] @ (E[v] @ X)[:3]
                    u_, v_ = q[0] / q[2], q[1] / q[2]
                    ok = q[2] > 0 and 0 <= u_ <= w - 1 and 0 <= v_ <= h - 1
                    vals.append(bilinear_at(feats[v], u_, v_) if ok else np.zeros(C))
                out[:, i, y - y0, x - x0] = np.var(np.stack(vals), axis=0)
    return out


@pytest.mark.parametrize("dtype,tol", [(torch.float64, 1e-10), (torch.float32, 2e-6)])
def test_engine_crop_cost_matches_kornia_free_reference(dtype, tol):
    """The engine's crop (offset reference crop, source windows) and its torch-backend cost against the float64
    reference. float32 tolerance: the coordinates' float32 rounding (~1e-6 px at 16 px) times feature gradients
    ≤ 1 per px, on variances of features in [0, 1] (measured 1.3e-7)."""
    _, K, E = ring_rig(3, 64, 48, seed=4, dtype=dtype)
    K_feat = intrinsics_scale(K[0], 0.25)
    feats = torch.rand(3, 4, 12, 16, generator=torch.Generator().manual_seed(5), dtype=torch.float64).to(dtype)
    depths = depth_hypotheses(0.8, 3.0, 5)[0, 1:4].to(dtype)
    crop = (2, 9, 3, 12)
    got = torch_crop_cost(crop_views(feats, K_feat, E[0], depths, crop), depths)[0]
    want = _reference_cost(feats.double().numpy(), K_feat.double().numpy(), E[0].double().numpy(),
                           depths.double().tolist(), crop)
    diff = np.abs(got.double().numpy() - want).max()
    print(f"torch backend crop cost ({dtype}) vs Kornia-free float64 reference: max |diff| {diff:.1e}")
    assert got.shape == want.shape and diff < tol
    assert want.max() > 1e-3  # the sources differ: a cost that is not trivially 0
