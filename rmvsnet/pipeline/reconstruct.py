"""Scene reconstruction: depth per view → (refinement) → photometric filter → geometric filter →
visibility-based fusion with mean averaging → coloured ``OUT/fused.ply`` (+ ``OUT/fused.png``).

Each stage is optional so that the paper's post-processing ablation can be run; the defaults are
the paper's. Every output is written atomically and views already done are skipped, so a killed
run re-run produces the same point cloud as an uninterrupted one.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from rmvsnet.data.scene import Scene
from rmvsnet.errors import RunNotice
from rmvsnet.geometry import intrinsics_scale
from rmvsnet.pipeline.depth import (
    DEPTH_WRITES,
    DepthOptions,
    check_depth_output,
    check_finite_output,
    read_view_depth,
    run_depth,
)
from rmvsnet.pipeline.filtering import geometric_filter, photometric_mask
from rmvsnet.pipeline.fusion import FusedCloud, FusionConfig, fuse_depth_maps
from rmvsnet.pipeline.pictures import render_point_cloud, save_png
from rmvsnet.pipeline.pointcloud import write_ply
from rmvsnet.pipeline.refine import RefinementConfig

#: Default photometric thresholds per model: 0.1 for the GRU (tuned on seeds 40001-40002, docs/RESULTS.md; the
#: paper's 0.3 keeps fewer points than the F-score wants here), 0.3 for spatial / wta (the paper's, not tuned),
#: 0.8 for MVSNet's 3D CNN (whole or windowed); the ZNCC sweep's softmax confidences are flatter (median ≈ 0.1
#: on synthetic ring scenes), so 0.1.
PROB_THRESHOLDS = {"gru": 0.1, "spatial": 0.3, "wta": 0.3, "cnn3d": 0.8, "cnn3d-window": 0.8, "zncc": 0.1}

__all__ = ["PROB_THRESHOLDS", "RECONSTRUCT_WRITES", "ReconstructOptions", "ReconstructResult", "reconstruct",
           "fuse_scene"]

#: what ``reconstruct`` writes in its output folder
RECONSTRUCT_WRITES = (*DEPTH_WRITES, "fused.ply", "fused.png")


@dataclass
class ReconstructOptions:
    """Post-processing parameters. The paper's, except three measured choices (docs/RESULTS.md, the paper's
    Table 3 rows; ``benchmarks/postprocess.py --tune`` on the tuning scenes objects 40001–40002 and ring 40001,
    ranked by the F-score at 0.5 % and 1 % of the depth range): refinement at ×2 the network's depth
    resolution (the paper's Tanks and Temples setting; fusing 1/4-resolution maps leaves the cloud too
    sparse), a GRU probability ≥ 0.1 rather than 0.3, and consistency with ≥ 1 source view rather than
    the paper's 3, which is for DTU's 49-view scenes with 10 sources (``prob_thresh=0.3,
    min_consistent=3`` reproduces it). With 5 sources, the stricter settings trade more recall than they
    gain in precision. Reprojection error < 1 px and relative depth difference < 0.01 as in the paper."""

    depth: DepthOptions = field(
        default_factory=lambda: DepthOptions(refine=True, refinement=RefinementConfig(upsample=2)))
    prob_thresh: float = 0.1
    min_consistent: int = 1
    reproj_px: float = 1.0
    rel_depth: float = 0.01
    max_sources: int = 10
    photometric_filter: bool = True
    geometric_filter: bool = True
    visibility_fusion: bool = True
    fusion: FusionConfig = field(default_factory=FusionConfig)


@dataclass
class ReconstructResult:
    ply: Path
    picture: Path
    num_points: int
    views: list[int]


def _colours_at(scene: Scene, vid: int, scale: float, h: int, w: int) -> torch.Tensor:
    img = torch.from_numpy(scene.load_view(vid, scale=scale, with_depth=False).image).permute(2, 0, 1)[None]
    return F.interpolate(img, size=(h, w), mode="area")[0]  # (3, h, w)


def _pad_to(x: torch.Tensor, h: int, w: int) -> torch.Tensor:
    """(..., h0, w0) → (..., h, w), zeros at the bottom and right (``x`` itself when it has that size)."""
    if tuple(x.shape[-2:]) == (h, w):
        return x
    return F.pad(x, (0, w - x.shape[-1], 0, h - x.shape[-2]))


def fuse_scene(scene: Scene, out: str | Path, views: list[int], opts: ReconstructOptions) -> FusedCloud:
    """Filter and fuse the depth maps already written in ``out`` for ``views``.

    Views are read one at a time and kept as float32 depth and a bool mask (5 bytes per pixel); the
    geometric filter and the fusion stream over them (their own state is compact: see
    :func:`geometric_filter` and :func:`fuse_depth_maps`), and colours are read when a view emits.
    """
    out = Path(out)
    depths, valid, Ks, Es = [], [], [], []
    for v in views:
        vd = read_view_depth(out, v)
        d = torch.from_numpy(vd.refined if vd.refined is not None else vd.depth).float()
        Ks.append(intrinsics_scale(torch.from_numpy(vd.K), d.shape[1] / vd.depth.shape[1],
                                   d.shape[0] / vd.depth.shape[0]))
        Es.append(torch.from_numpy(vd.E))
        ok = torch.isfinite(d) & (d > 0)
        if opts.photometric_filter:
            p = torch.from_numpy(vd.prob).float()[None, None]
            p = F.interpolate(p, size=d.shape, mode="nearest") if p.shape[-2:] != d.shape else p
            ok &= photometric_mask(p[0, 0], opts.prob_thresh)
        depths.append(torch.where(ok, d, torch.zeros(())))
        valid.append(ok)
        del vd, d, ok
    # Views of different sizes (portrait and landscape photos) keep their own sizes: each map is padded at the
    # bottom and right with depth 0 ("no depth"), which the filters and fusion treat as a pixel outside the
    # view (sampling a source needs all its bilinear taps to hold a depth), so pixel coordinates, K and every
    # test are the view's own.
    sizes = [tuple(d.shape) for d in depths]
    h, w = max(s[0] for s in sizes), max(s[1] for s in sizes)
    for i in range(len(views)):  # one view at a time: the unpadded map is freed as its padded one is made
        depths[i], valid[i] = _pad_to(depths[i], h, w), _pad_to(valid[i], h, w)
    K = torch.stack(Ks).double()
    E = torch.stack(Es).double()
    index = {v: i for i, v in enumerate(views)}
    sources = [[index[s] for s, _ in scene.views[v].sources if s in index][: opts.max_sources] for v in views]
    if opts.geometric_filter:
        g = geometric_filter(depths, K, E, sources, reproj_px=opts.reproj_px, rel_depth=opts.rel_depth,
                             min_consistent=opts.min_consistent, valid=valid)
        del depths, valid
        fused_depth = g.mean_depth.masked_fill_(~g.mask, 0)  # in place: float32, 0 where filtered out
        del g
    else:
        fused_depth = depths  # photometrically filtered pixels are already 0
        del valid

    def colours(i: int) -> torch.Tensor:
        return _pad_to(_colours_at(scene, views[i], opts.depth.scale, *sizes[i]), h, w)

    cfg = opts.fusion if opts.visibility_fusion else FusionConfig(**{**opts.fusion.__dict__, "visibility": False})
    return fuse_depth_maps(fused_depth, colours, K, E, sources, None, cfg)


def _write_empty_ply(path: Path) -> None:
    """A valid PLY with no vertex (Open3D refuses to write empty clouds)."""
    from rmvsnet.data.io import write_text

    write_text(path, "ply\nformat ascii 1.0\nelement vertex 0\nproperty float x\nproperty float y\n"
               "property float z\nproperty uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n")


def reconstruct(scene: Scene, out: str | Path, model: torch.nn.Module, opts: ReconstructOptions | None = None,
                progress: bool = True, own_scene: bool = False) -> ReconstructResult:
    """Depth maps for every view (reusing those whose record matches), then filtering and fusion into
    ``out/fused.ply``.

    Args:
        own_scene: the scene was made by this run inside ``out`` (structure from motion into ``OUT/scene``).

    Raises:
        InputError: ``out`` would write over or around the scene (:func:`check_depth_output`), or a bad input.
    """
    opts = opts or ReconstructOptions()
    check_depth_output(scene, out, RECONSTRUCT_WRITES, own_scene=own_scene)
    out = Path(out)
    views = run_depth(scene, out, None, model, opts.depth, progress=progress, own_scene=own_scene)
    cloud = fuse_scene(scene, out, views, opts)
    ply = out / "fused.ply"
    if len(cloud.points) == 0:
        warnings.warn("fusion kept no point: every pixel was filtered out (lower --prob-thresh or "
                      "--min-consistent, or check the depth range); writing an empty fused.ply", RunNotice,
                      stacklevel=2)
        _write_empty_ply(ply)
    else:
        check_finite_output("the fused point cloud", cloud.points, ply)
        write_ply(ply, cloud.points, cloud.colors)
    # picture of the cloud from the first view's camera, at the image resolution
    v0 = scene.load_view(views[0], scale=opts.depth.scale, with_depth=False)
    H, W = v0.image.shape[:2]
    img = render_point_cloud(np.asarray(cloud.points), np.asarray(cloud.colors), v0.K, v0.E, W, H, point_size=2)
    pic = out / "fused.png"
    save_png(pic, img)
    return ReconstructResult(ply, pic, int(len(cloud.points)), views)
