"""Evaluation of point clouds (accuracy/completeness, precision/recall/F) and of depth maps, without MATLAB.

This module holds the simple definitions that work on any pair of clouds; the benchmarks' official
protocols, with their masks, alignment and thresholds, are its submodules: :mod:`.dtu` (DTU's MATLAB
evaluation), :mod:`.tanks` (Tanks and Temples) and :mod:`.eth3d` (ETH3D).

Conventions:
    * Accuracy = mean distance of the prediction to the ground truth, completeness = mean distance of the
      ground truth to the prediction, each over the distances below ``max_dist``; overall = their mean.
      With ``downsample=0.2``, ``max_dist=20`` (mm) this approximates DTU's numbers (a 0.2 mm voxel grid
      instead of DTU's greedy thinning, no observation mask or ground plane): use :mod:`.dtu` for the
      official ones.
    * Precision / recall = fraction of prediction→GT / GT→prediction distances below τ,
      F = 2PR / (P + R) (0 when both are 0), on the clouds as given (:mod:`.tanks` adds the alignment,
      crop and per-scene τ of Tanks and Temples).

Nearest neighbours: Open3D's KD-tree (``KDTreeFlann``, through
``PointCloud.compute_point_cloud_distance``, which queries in parallel in C++). Measured on this
machine for 1M × 1M random points: 1.8 s, against 2.1 s for ``o3d.core.nns.NearestNeighborSearch``
and ~12 s for per-point ``KDTreeFlann.search_knn_vector_3d`` calls from Python.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from rmvsnet.errors import InputError

__all__ = ["MAX_VOXELS_PER_AXIS", "min_voxel_size", "voxel_downsample", "nearest_distances", "evaluate_clouds",
           "depth_metrics", "default_tau", "evaluate_depth_folder"]

#: DTU's evaluation settings, in mm.
DTU_DOWNSAMPLE = 0.2
DTU_MAX_DIST = 20.0


def _points(x, name: str) -> np.ndarray:
    a = x.detach().cpu().double().numpy() if isinstance(x, torch.Tensor) else np.asarray(x, dtype=np.float64)
    if a.ndim != 2 or a.shape[1] != 3:
        raise InputError(f"{name} must have shape (N, 3), got {a.shape}")
    if len(a) == 0:
        raise InputError(f"{name} holds no points")
    if not np.isfinite(a).all():
        raise InputError(f"{name} holds non-finite coordinates")
    return np.ascontiguousarray(a)


def _cloud(points: np.ndarray):
    import open3d as o3d

    return o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))


#: voxel indices per axis that the downsampling takes (Open3D indexes voxels with 32-bit integers)
MAX_VOXELS_PER_AXIS = 2**30


def min_voxel_size(points) -> float:
    """The smallest voxel edge :func:`voxel_downsample` takes for ``points`` (N, 3): the cloud's largest
    extent over :data:`MAX_VOXELS_PER_AXIS`.

    Example:
        >>> min_voxel_size(np.array([[0.0, 0, 0], [2.0**30, 1, 0]]))
        1.0
    """
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    if len(pts) == 0:
        return 0.0
    return float((pts.max(0) - pts.min(0)).max()) / MAX_VOXELS_PER_AXIS


def voxel_downsample(points, voxel: float) -> np.ndarray:
    """Replace the points in each voxel of edge ``voxel`` by their centroid (Open3D's
    ``voxel_down_sample``; the grid starts half a voxel below the cloud's minimum corner).

    Args:
        points: (N, 3). voxel: edge length > 0 in scene units.

    Returns:
        (M, 3) float64, M ≤ N, in no particular order.

    Example:
        >>> sorted(voxel_downsample(np.array([[0, 0, 0], [0.04, 0, 0], [0.5, 0, 0]]), 0.1)[:, 0].round(3).tolist())
        [0.02, 0.5]
    """
    if not (voxel > 0 and math.isfinite(voxel)):
        raise InputError(f"downsampling voxel size must be a finite number > 0, got {voxel}")
    pts = _points(points, "points")
    if voxel < min_voxel_size(pts):
        raise InputError(f"downsampling voxel size {voxel:g} is too small for a cloud "
                         f"{min_voxel_size(pts) * MAX_VOXELS_PER_AXIS:.6g} across (at most 2^30 voxels per axis); "
                         f"expected at least {min_voxel_size(pts):.3g}")
    return np.asarray(_cloud(pts).voxel_down_sample(float(voxel)).points)


def nearest_distances(query, reference) -> np.ndarray:
    """Euclidean distance from every query point to its nearest reference point, (N,) float64.

    Example:
        >>> nearest_distances(np.array([[0.0, 0, 3]]), np.array([[0.0, 0, 0], [0, 4, 0]])).tolist()
        [3.0]
    """
    q = _points(query, "query")
    r = _points(reference, "reference")
    return np.asarray(_cloud(q).compute_point_cloud_distance(_cloud(r)))


def _capped_mean(d: np.ndarray, max_dist: float | None) -> tuple[float, int]:
    used = d if max_dist is None else d[d < max_dist]
    return (float(used.mean()) if len(used) else math.nan), int(len(used))


def evaluate_clouds(
    pred,
    gt,
    tau: float,
    downsample: float | None = None,
    max_dist: float | None = None,
    downsample_gt: bool = False,
) -> dict:
    """Compare a predicted point cloud with the ground truth (module docstring).

    Args:
        pred: (P, 3) numpy array or tensor. gt: (G, 3).
        tau: distance threshold of precision / recall (scene units).
        downsample: voxel edge for :func:`voxel_downsample` of the prediction (DTU: 0.2 mm);
            ``None`` keeps every point.
        max_dist: distances at or above it are left out of accuracy / completeness (DTU: 20 mm);
            precision / recall always use every point.
        downsample_gt: downsample the ground truth too (DTU's GT is already at 0.2 mm).

    Returns:
        dict with ``accuracy``, ``completeness``, ``overall`` (NaN when no distance is below the
        cap), ``precision``, ``recall``, ``fscore``, ``tau``, and counts ``n_pred``, ``n_gt`` (after
        downsampling), ``n_pred_used``, ``n_gt_used`` (below the cap).

    Example:
        >>> r = evaluate_clouds(np.array([[0.0, 0, 0], [0, 0, 1]]), np.array([[0.0, 0, 0.1]]), tau=0.5)
        >>> round(r["accuracy"], 3), r["completeness"], r["precision"], r["recall"], round(r["fscore"], 3)
        (0.5, 0.1, 0.5, 1.0, 0.667)
    """
    if not tau > 0:
        raise InputError(f"tau must be > 0, got {tau}")
    if max_dist is not None and not max_dist > 0:
        raise InputError(f"max_dist must be > 0, got {max_dist}")
    p = _points(pred, "prediction")
    g = _points(gt, "ground truth")
    if downsample is not None:
        p = voxel_downsample(p, downsample)
        if downsample_gt:
            g = voxel_downsample(g, downsample)
    d_pg = nearest_distances(p, g)  # accuracy side
    d_gp = nearest_distances(g, p)  # completeness side
    acc, n_p_used = _capped_mean(d_pg, max_dist)
    comp, n_g_used = _capped_mean(d_gp, max_dist)
    precision = float((d_pg < tau).mean())
    recall = float((d_gp < tau).mean())
    fscore = 2 * precision * recall / (precision + recall) if precision + recall > 0 else 0.0
    return {
        "accuracy": acc,
        "completeness": comp,
        "overall": (acc + comp) / 2,
        "precision": precision,
        "recall": recall,
        "fscore": fscore,
        "tau": float(tau),
        "n_pred": int(len(p)),
        "n_gt": int(len(g)),
        "n_pred_used": n_p_used,
        "n_gt_used": n_g_used,
    }


def _map(x, name: str) -> np.ndarray:
    a = x.detach().cpu().double().numpy() if isinstance(x, torch.Tensor) else np.asarray(x, dtype=np.float64)
    if a.ndim != 2:
        raise InputError(f"{name} depth map must have shape (H, W), got {a.shape}")
    return a


def depth_metrics(
    pred,
    gt,
    depth_interval: float | None = None,
    depth_range: tuple[float, float] | None = None,
    interval_multiples: tuple[float, ...] = (1.0, 2.0, 4.0),
    range_fraction: float = 0.01,
) -> dict:
    """Compare a depth map with ground truth at the same resolution.

    Definitions (GT pixel valid: finite and > 0; predicted: finite and > 0):
        * ``mae``: mean |pred − gt| over valid GT pixels that have a prediction (NaN if none).
        * ``completeness``: fraction of valid GT pixels that have a prediction.
        * ``within_{k}_interval``: fraction of valid GT pixels predicted with |pred − gt| < k ·
          ``depth_interval``; missing predictions count as failures, so a filtered depth map is
          not rewarded for dropping hard pixels. Present when ``depth_interval`` is given.
        * ``within_{100·f}pct_range``: same with the threshold ``f · (d_max − d_min)`` of
          ``depth_range``. Present when ``depth_range`` is given.

    Args:
        pred, gt: (H, W) arrays or tensors, 0 = none.
        depth_interval: the depth step, e.g. the cam file's DEPTH_INTERVAL (DTU: 2.5 mm).
        depth_range: (d_min, d_max) of the view.
        interval_multiples: the k above. range_fraction: the f above.

    Returns:
        dict of floats, plus counts ``n_valid`` and ``n_predicted``.

    Example:
        >>> gt = np.array([[1.0, 2.0], [3.0, 0.0]]); pred = np.array([[1.1, 2.5], [0.0, 9.0]])
        >>> m = depth_metrics(pred, gt, depth_interval=0.2)
        >>> round(m["mae"], 3), round(m["completeness"], 3), round(m["within_1_interval"], 3)
        (0.3, 0.667, 0.333)
    """
    p = _map(pred, "predicted")
    g = _map(gt, "ground-truth")
    if p.shape != g.shape:
        raise InputError(f"predicted depth {p.shape} and ground truth {g.shape} differ in size")
    valid = np.isfinite(g) & (g > 0)
    both = valid & np.isfinite(p) & (p > 0)
    n_valid, n_both = int(valid.sum()), int(both.sum())
    err = np.abs(p[both] - g[both])
    out = {
        "mae": float(err.mean()) if n_both else math.nan,
        "completeness": n_both / n_valid if n_valid else math.nan,
        "n_valid": n_valid,
        "n_predicted": n_both,
    }

    def frac(thr: float) -> float:
        return float((err < thr).sum() / n_valid) if n_valid else math.nan

    if depth_interval is not None:
        if not depth_interval > 0:
            raise InputError(f"depth_interval must be > 0, got {depth_interval}")
        for k in interval_multiples:
            out[f"within_{k:g}_interval"] = frac(k * depth_interval)
    if depth_range is not None:
        lo, hi = depth_range
        if not hi > lo:
            raise InputError(f"depth_range must satisfy d_min < d_max, got {depth_range}")
        out[f"within_{100 * range_fraction:g}pct_range"] = frac(range_fraction * (hi - lo))
    return out


#: Default precision/recall threshold as a fraction of the GT bounding-box diagonal.
DEFAULT_TAU_FRACTION = 0.005


def default_tau(gt, fraction: float = DEFAULT_TAU_FRACTION) -> float:
    """τ = ``fraction`` (0.5 %) of the ground truth's axis-aligned bounding-box diagonal.

    Example:
        >>> default_tau(np.array([[0.0, 0, 0], [3, 4, 0]]))
        0.025
    """
    g = _points(gt, "ground truth")
    tau = float(np.linalg.norm(g.max(0) - g.min(0))) * fraction
    if not tau > 0:
        raise InputError("the ground truth's bounding box has zero size; give tau explicitly")
    return tau


def _nearest_to_grid(a: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """Sample a map at the pixel centres of a smaller grid whose size divides it by an integer
    factor (up to the bottom/right crop the pipeline applies): pixel j ← pixel j·f + f // 2."""
    fy, fx = a.shape[0] // shape[0], a.shape[1] // shape[1]
    return np.ascontiguousarray(a[fy // 2 :: fy, fx // 2 :: fx][: shape[0], : shape[1]])


def _depth_pair(pred: np.ndarray, gt: np.ndarray, pred_path) -> tuple[np.ndarray, np.ndarray]:
    """Bring prediction and GT to the prediction's resolution (or the GT's, if smaller)."""
    if pred.shape == gt.shape:
        return pred, gt
    if gt.shape[0] >= pred.shape[0] and gt.shape[1] >= pred.shape[1]:
        g = _nearest_to_grid(gt, pred.shape)
        if g.shape == pred.shape:
            return pred, g
    elif gt.shape[0] <= pred.shape[0] and gt.shape[1] <= pred.shape[1]:
        p = _nearest_to_grid(pred, gt.shape)
        if p.shape == gt.shape:
            return p, gt
    raise InputError(f"depth map {pred.shape[1]}x{pred.shape[0]} does not match the ground truth "
                     f"{gt.shape[1]}x{gt.shape[0]} by an integer factor", pred_path)


def evaluate_depth_folder(depths_dir, scene) -> dict:
    """Per-view :func:`depth_metrics` of a run's depth maps against a scene's GT depth maps.

    For every scene view with GT (``depths/{v:08d}.pfm``), the prediction is
    ``depths_dir/{v:08d}_refined.pfm`` if present, else ``{v:08d}_init.pfm``. Maps are compared at
    the prediction's resolution (1/4 of the image for the network): the GT is sampled by nearest
    neighbour at the prediction's pixel centres (GT pixel ``j·f + f // 2`` for an integer factor
    ``f``), which invents no depth. Depth interval and range come from the run's cam file
    (``depths_dir/../cams/{v:08d}_cam.txt``) when there is one, else the scene's.

    Args:
        depths_dir: folder of PFMs written by ``rmvsnet depth`` / ``reconstruct`` (``OUT/depths``).
        scene: a :class:`rmvsnet.data.scene.Scene` or its folder.

    Returns:
        ``{"views": {id: metrics}, "mean": mean of each metric over views, "missing": [ids]}``.
    """
    from pathlib import Path

    from rmvsnet.data.io import read_cam, read_pfm
    from rmvsnet.data.scene import Scene

    depths_dir = Path(depths_dir)
    if not depths_dir.is_dir():
        raise InputError("depth folder not found; expected OUT/depths of rmvsnet reconstruct", depths_dir)
    if not isinstance(scene, Scene):
        scene = Scene.from_folder(scene)
    views, missing = {}, []
    with_gt = [v for v in scene.ids if scene.views[v].depth_path is not None]
    if not with_gt:
        raise InputError("the scene has no ground-truth depth maps (depths/{id:08d}.pfm)", scene.root)
    for v in with_gt:
        stem = f"{v:08d}"
        path = depths_dir / f"{stem}_refined.pfm"
        if not path.exists():
            path = depths_dir / f"{stem}_init.pfm"
        if not path.exists():
            missing.append(v)
            continue
        pred = read_pfm(path)
        gt = read_pfm(scene.views[v].depth_path)
        if pred.ndim != 2 or gt.ndim != 2:
            raise InputError("depth maps must be 1-channel PFMs", path if pred.ndim != 2 else scene.views[v].depth_path)
        pred, gt = _depth_pair(pred, np.where(np.isfinite(gt), gt, 0), path)
        run_cam = depths_dir.parent / "cams" / f"{stem}_cam.txt"
        cam = read_cam(run_cam) if run_cam.exists() else scene.views[v].cam
        interval = cam.depth_interval
        if interval is None and cam.depth_max is not None and cam.depth_num:
            interval = (cam.depth_max - cam.depth_min) / (cam.depth_num - 1)
        rng = (cam.depth_min, cam.depth_max) if cam.depth_max is not None and cam.depth_max > cam.depth_min else None
        views[v] = depth_metrics(pred, gt, interval, rng)
    if not views:
        raise InputError(f"no depth maps for the scene's {len(with_gt)} views with ground truth; expected "
                         f"{{id:08d}}_refined.pfm or _init.pfm", depths_dir)
    keys = [k for k in next(iter(views.values())) if all(k in m for m in views.values())]
    mean = {}
    for k in keys:
        vals = np.array([views[v][k] for v in views], dtype=np.float64)
        mean[k] = float(np.nanmean(vals)) if np.isfinite(vals).any() else math.nan
    return {"views": views, "mean": mean, "missing": missing}
