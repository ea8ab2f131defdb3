"""Depth-map accuracy of a model on scenes with ground truth (used by the ablation and Middlebury
benchmarks and by the shipped-weights tests).

Metrics follow :func:`rmvsnet.pipeline.evaluation.depth_metrics` at the prediction's resolution (the
GT is sampled at the centres of the prediction's pixels); the "depth interval" is the uniform one,
``(d_max − d_min) / (D − 1)`` (the cam file's DEPTH_INTERVAL convention), whatever the sampling.
"""

from __future__ import annotations

import numpy as np
import torch

from rmvsnet.data.scene import Scene
from rmvsnet.pipeline.depth import DepthOptions, estimate_view_depth
from rmvsnet.pipeline.evaluation import depth_metrics

__all__ = ["gt_at_resolution", "evaluate_scene_depths", "mean_metrics"]


def gt_at_resolution(gt: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """Nearest GT sample at the centres of a coarser (h, w) grid (integer pixel centres)."""
    H, W = gt.shape
    h, w = shape
    ys = np.clip(np.floor((np.arange(h) + 0.5) * H / h).astype(int), 0, H - 1)
    xs = np.clip(np.floor((np.arange(w) + 0.5) * W / w).astype(int), 0, W - 1)
    return np.ascontiguousarray(gt[ys][:, xs])


def evaluate_scene_depths(scene: Scene, model: torch.nn.Module, opts: DepthOptions,
                          views: list[int] | None = None, use_refined: bool = True) -> list[dict]:
    """Per-view depth metrics of ``model`` on ``scene`` (views with GT only)."""
    out = []
    for v in views or scene.ids:
        if scene.views[v].depth_path is None:
            continue
        vd = estimate_view_depth(scene, v, model, opts)
        pred = vd.refined if (use_refined and vd.refined is not None) else vd.depth
        gt = scene.load_view(v, scale=opts.scale, num_depth=opts.num_depth).depth
        g = gt_at_resolution(gt, pred.shape)
        interval = (vd.depth_max - vd.depth_min) / (vd.num_depth - 1)
        m = depth_metrics(pred, g, depth_interval=interval, depth_range=(vd.depth_min, vd.depth_max))
        m["view"] = v
        out.append(m)
    return out


def mean_metrics(rows: list[dict]) -> dict:
    keys = [k for k in rows[0] if k not in ("view", "n_valid", "n_predicted")]
    return {k: float(np.nanmean([r[k] for r in rows])) for k in keys}
