"""Geometry on a rendered scene: warping a source image into the reference with the GT depth gives a
far smaller photometric error than with a wrong depth (the premise of plane-sweep stereo)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from rmvsnet.data import Scene
from rmvsnet.data.synthetic import generate_scene
from rmvsnet.geometry import reproject_depth, sample_map, warp_to_planes


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    path = generate_scene(tmp_path_factory.mktemp("warp"), seed=7, num_views=3, size=(160, 128), kind="ring",
                          photometric_jitter=0.0, gt_points=5_000, gt_samples=50_000)
    return Scene.from_folder(path)


def _t(a):
    return torch.from_numpy(np.ascontiguousarray(a)).to(torch.float64)[None]


def _warp_with_depth(ref, src, depth):
    """Source image and validity sampled at where each reference pixel's point (at ``depth``) lands."""
    uv, z = reproject_depth(_t(depth), _t(ref.K), _t(ref.E), _t(src.K), _t(src.E))
    img = sample_map(_t(src.image).permute(0, 3, 1, 2), uv)[0].permute(1, 2, 0).numpy()
    H, W = src.depth.shape
    inside = ((z[0] > 0) & (uv[0, ..., 0] >= 0) & (uv[0, ..., 0] <= W - 1) & (uv[0, ..., 1] >= 0)
              & (uv[0, ..., 1] <= H - 1)).numpy()
    d_src = sample_map(_t(src.depth)[:, None], uv)[0, 0].numpy()
    return img, inside, d_src, z[0].numpy()


def test_gt_depth_minimises_photometric_error(scene):
    ref_id = 0
    src_id = scene.source_ids(ref_id, 2)[0]
    ref, src = scene.load_view(ref_id), scene.load_view(src_id)
    img_gt, inside, d_src, z = _warp_with_depth(ref, src, ref.depth)
    # pixels valid in both views: surface in the reference, same surface (not occluded) in the source
    both = (ref.depth > 0) & inside & (np.abs(d_src - z) < 0.005 * np.maximum(z, 1e-9))
    assert both.mean() > 0.2
    errors = {}
    for factor in (0.9, 1.0, 1.1):
        img, ok, _, _ = _warp_with_depth(ref, src, ref.depth * factor)
        m = both & ok
        errors[factor] = np.abs(img - ref.image)[m].mean()
    assert errors[1.0] < 0.03  # bilinear resampling of near-Nyquist texture costs a little
    assert errors[1.0] < 0.25 * min(errors[0.9], errors[1.1]), errors


def test_plane_sweep_cost_minimum_at_gt_plane(scene):
    """warp_to_planes over hypotheses around the GT: per pixel, the plane nearest the GT depth wins most often."""
    ref, src = scene.load_view(0), scene.load_view(scene.source_ids(0, 2)[0])
    valid = ref.depth > 0
    hyps = torch.linspace(ref.depth_min, ref.depth_max, 48, dtype=torch.float64)[None]
    img_src = _t(src.image).permute(0, 3, 1, 2)
    warped, mask = warp_to_planes(img_src, _t(ref.K), _t(ref.E), _t(src.K), _t(src.E), hyps)
    warped = warped[0]  # (C, D, H, W)
    mask = mask[0]  # (D, H, W)
    ref_img = _t(ref.image).permute(0, 3, 1, 2)[0]  # (C, H, W)
    cost = (warped - ref_img[:, None]).abs().mean(0)  # (D, H, W)
    cost = torch.where(mask > 0.5, cost, torch.full_like(cost, 1e3))
    # 5x5 box aggregation, as any plane sweep does, to rule out single-pixel coincidences
    cost = torch.nn.functional.avg_pool2d(cost[None], 5, stride=1, padding=2, count_include_pad=False)[0]
    best = hyps[0][cost.argmin(0)].numpy()
    near = np.abs(best - ref.depth) <= 1.5 * float(hyps[0, 1] - hyps[0, 0])
    assert near[valid].mean() > 0.5
