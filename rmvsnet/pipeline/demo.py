"""The README's main job: generate a synthetic scene, reconstruct it with the shipped weights,
evaluate against its ground truth, and say where the outputs are."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from rmvsnet.data.scene import Scene
from rmvsnet.inference import DEFAULT_DIRECTION
from rmvsnet.models.streaming import DEFAULT_SUBPLANE
from rmvsnet.pipeline.depth import DepthOptions
from rmvsnet.pipeline.reconstruct import ReconstructOptions, reconstruct
from rmvsnet.pipeline.refine import RefinementConfig

__all__ = ["DemoConfig", "run_demo"]


@dataclass
class DemoConfig:
    seed: int = 7
    kind: str = "ring"
    views: int = 6
    size: tuple[int, int] = (320, 256)
    num_depth: int = 96
    regularizer: str = "gru"
    refine: bool = True
    backend: str = "auto"  # the depth engine's backend (DepthOptions.backend)
    direction: str = DEFAULT_DIRECTION  # the sweep (DepthOptions.direction)
    subplane: int = DEFAULT_SUBPLANE  # planes each side of the winner in its depth (DepthOptions.subplane)
    device: str = "auto"  # auto | cpu | cuda (DepthOptions.device)


def run_demo(out: str | Path, cfg: DemoConfig | None = None, weights: str | None = None, progress: bool = True) -> dict:
    """Returns a dict with the metrics and the paths written."""
    from rmvsnet.data.synthetic import generate_scene
    from rmvsnet.pipeline.depth import read_view_depth
    from rmvsnet.pipeline.evaluation import depth_metrics, evaluate_clouds
    from rmvsnet.pipeline.pointcloud import read_ply
    from rmvsnet.weights import load_weights_option

    cfg = cfg or DemoConfig()
    out = Path(out)
    scene_dir = out / "scene"
    # a path, or a shipped name (authors-dtu, authors-synthetic) as rmvsnet depth takes; a bad weights file fails
    # before any compute
    model = load_weights_option(cfg.regularizer, weights)
    if not (scene_dir / "pair.txt").exists():
        generate_scene(scene_dir, seed=cfg.seed, num_views=cfg.views, size=cfg.size, kind=cfg.kind,
                       num_depth=cfg.num_depth)
    scene = Scene.from_folder(scene_dir)
    opts = ReconstructOptions(depth=DepthOptions(num_views=5, num_depth=cfg.num_depth, refine=cfg.refine,
                                                 refinement=RefinementConfig(upsample=2), backend=cfg.backend,
                                                 device=cfg.device, direction=cfg.direction,
                                                 subplane=cfg.subplane))
    rec_dir = out / "reconstruction"
    res = reconstruct(scene, rec_dir, model, opts, progress=progress)
    pred, _ = read_ply(res.ply)
    gt, _ = read_ply(scene_dir / "gt.ply")
    diag = float(np.linalg.norm(gt.max(0) - gt.min(0)))
    tau = 0.005 * diag
    cloud = evaluate_clouds(pred, gt, tau=tau, max_dist=20 * tau)
    per_view = []
    for v in res.views:
        vd = read_view_depth(rec_dir, v)
        gt_d = scene.load_view(v).depth
        d = vd.refined if vd.refined is not None else vd.depth
        # compare at the prediction's resolution: GT sampled at its pixel centres
        f = gt_d.shape[0] // d.shape[0]
        g = gt_d[f // 2 :: f, f // 2 :: f][: d.shape[0], : d.shape[1]] if f > 1 else gt_d
        interval = (vd.depth_max - vd.depth_min) / (vd.num_depth - 1)
        per_view.append(depth_metrics(torch.from_numpy(d), torch.from_numpy(np.ascontiguousarray(g)), interval))
    keys = per_view[0].keys()
    depth_mean = {k: float(np.mean([float(m[k]) for m in per_view])) for k in keys}
    return {"cloud": cloud, "depth": depth_mean, "tau": tau, "ply": str(res.ply), "picture": str(res.picture),
            "depth_dir": str(rec_dir / "depths"), "scene": str(scene_dir), "points": res.num_points}
