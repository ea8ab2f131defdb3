"""DTU's official point-cloud evaluation (the MATLAB ``BaseEvalMain_web`` / ``PointCompareMain`` /
``ComputeStat_web`` scripts), re-implemented in numpy, scipy and Open3D. Units: mm.

What it computes, step by step (each step names the MATLAB behaviour it reproduces):
    1. The prediction is thinned by greedy distance-based downsampling (``reducePts_haa``): the points are
       visited in a random order and every point still present removes all others within ``min_spacing``
       (0.2 mm, distances ≤ it). Kept points are then more than 0.2 mm apart and every removed point is
       within 0.2 mm of a kept one. The order is ``numpy.random.default_rng(seed).permutation(N)``
       (MATLAB's ``randperm`` stream cannot be reproduced, so counts differ from MATLAB's by the
       randomness of the thinning only). The ground truth is not thinned (DTU ships it at 0.2 mm).
    2. Observation mask (``ObsMask{scan}_10.mat``): a predicted point ``x`` falls in voxel
       ``round((x − BB[0]) / Res)`` (0-based; MATLAB's round, halves away from zero); it is kept for
       accuracy only if that voxel is inside the grid and set.
    3. Ground plane (``Plane{scan}.mat``): a ground-truth point ``x`` is kept for completeness only if
       ``[x 1] · P > 0`` (the script's ``StlAbovePlane``). The plane filters the ground truth, the mask the
       prediction, as in the script.
    4. Distances to the nearest neighbour (exact, Open3D's KD-tree): prediction → GT for accuracy,
       GT → every thinned predicted point for completeness. MATLAB's ``MaxDistCP`` only searches points in
       a grid of 60 mm cells starting at ``BB[0]`` (``floor((BB[1] − BB[0]) / 60) + 1`` cells per axis);
       a point outside it gets the value 60, so it is excluded below. We apply the same rule.
    5. Outliers: distances at or above ``max_dist`` (20 mm, the script's ``MaxDist = 20``) are
       **excluded** from the means (``Ddata(Ddata < MaxDist)``), not clamped: a clamp would mix a fixed
       20 mm into the mean for every far point, which the script does not do.
    6. accuracy = mean of the kept prediction → GT distances, completeness = mean of the kept GT →
       prediction distances, overall = their mean; the medians are reported too (``MedData``, ``MedStl``).
"""

from __future__ import annotations

import math

import numpy as np

from rmvsnet.data.benchmarks import ObservationMask
from rmvsnet.errors import InputError
from rmvsnet.pipeline.evaluation import _points, nearest_distances

__all__ = ["DTU_MIN_SPACING", "DTU_MAX_DIST", "DTU_SEARCH_CELL", "greedy_downsample", "observed",
           "above_plane", "in_search_grid", "evaluate_dtu"]

#: Minimum point spacing of the thinned prediction (``dst = 0.2``), mm.
DTU_MIN_SPACING = 0.2
#: Outlier cap of the statistics (``MaxDist = 20`` in ``ComputeStat_web``), mm.
DTU_MAX_DIST = 20.0
#: Cell size of ``MaxDistCP``'s search grid (``MaxDist = 60`` in ``PointCompareMain``), mm.
DTU_SEARCH_CELL = 60.0


def greedy_downsample(points, min_spacing: float = DTU_MIN_SPACING, seed: int = 0) -> np.ndarray:
    """Indices of the points DTU's greedy thinning keeps (module docstring, step 1).

    Visit order ``rng.permutation(N)`` with ``rng = numpy.random.default_rng(seed)``; a visited point that
    is still present is kept and removes every point within ``min_spacing`` of it. The result equals that
    sequential loop, computed in vectorised rounds over the neighbour pairs (scipy's KD-tree
    ``query_pairs``): a point is removed once an earlier-visited neighbour is kept, and kept once all
    its earlier-visited neighbours are removed. Memory: the pairs, 16 bytes each while they are found,
    8 after.

    Args:
        points: (N, 3). min_spacing: > 0, same units. seed: the order's seed.

    Returns:
        (M,) int64 indices into ``points``, increasing.

    Example:
        >>> pts = np.array([[0.0, 0, 0], [0.1, 0, 0], [0.25, 0, 0], [1, 0, 0]])
        >>> keep = greedy_downsample(pts, 0.2, seed=0)
        >>> d = np.linalg.norm(pts[keep][:, None] - pts[keep][None], axis=-1)
        >>> bool((d[np.triu_indices(len(keep), 1)] > 0.2).all()), 3 in keep.tolist()
        (True, True)
    """
    from scipy.spatial import cKDTree

    if not min_spacing > 0:
        raise InputError(f"minimum point spacing must be > 0, got {min_spacing}")
    p = _points(points, "points")
    n = len(p)
    order = np.random.default_rng(seed).permutation(n)
    rank = np.empty(n, dtype=np.int32 if n < 2**31 else np.int64)  # int32 halves the pairs' memory
    rank[order] = np.arange(n)
    pairs = cKDTree(p).query_pairs(float(min_spacing), output_type="ndarray")  # (P, 2), distance <= r
    a, b = rank[pairs[:, 0]], rank[pairs[:, 1]]
    del pairs
    lo, hi = np.minimum(a, b), np.maximum(a, b)  # hi is visited after lo
    del a, b
    kept = np.zeros(n, dtype=bool)
    removed = np.zeros(n, dtype=bool)
    undecided = np.ones(n, dtype=bool)
    while undecided.any():
        removed[hi[kept[lo]]] = True
        undecided &= ~removed
        live = undecided[hi] & ~removed[lo]  # pairs that can still decide something
        lo, hi = lo[live], hi[live]
        blocked = np.zeros(n, dtype=bool)
        blocked[hi[undecided[lo]]] = True  # an earlier neighbour is still undecided
        newly = undecided & ~blocked
        kept |= newly
        undecided &= ~newly
    return np.sort(order[kept])


def _matlab_round(v: np.ndarray) -> np.ndarray:
    return np.sign(v) * np.floor(np.abs(v) + 0.5)


def observed(points, obs: ObservationMask) -> np.ndarray:
    """(N,) bool: the point's voxel ``round((x − BB[0]) / Res)`` is inside the grid and set (step 2).

    Example:
        >>> m = ObservationMask(np.array([[[True, False]]]), np.array([[0.0, 0, 0], [1, 1, 2]]), 1.0)
        >>> observed(np.array([[0.2, 0, 0.4], [0, 0, 0.6], [0, 0, -0.6], [0, 0, 5]]), m).tolist()
        [True, False, False, False]
    """
    p = _points(points, "points")
    v = _matlab_round((p - obs.bb[0]) / obs.res).astype(np.int64)
    shape = np.array(obs.mask.shape)
    inside = ((v >= 0) & (v < shape)).all(axis=1)
    out = np.zeros(len(p), dtype=bool)
    vi = v[inside]
    out[inside] = obs.mask[vi[:, 0], vi[:, 1], vi[:, 2]]
    return out


def above_plane(points, plane) -> np.ndarray:
    """(N,) bool: ``[x 1] · P > 0`` (step 3).

    Example:
        >>> above_plane(np.array([[0.0, 0, 6], [0, 0, 4]]), np.array([0.0, 0, 1, -5])).tolist()
        [True, False]
    """
    p = _points(points, "points")
    plane = np.asarray(plane, dtype=np.float64).ravel()
    if plane.shape != (4,):
        raise InputError(f"ground plane must hold 4 numbers, got {plane.shape}")
    return p @ plane[:3] + plane[3] > 0


def in_search_grid(points, bb, cell: float = DTU_SEARCH_CELL) -> np.ndarray:
    """(N,) bool: inside ``MaxDistCP``'s grid of ``cell``-sized cells from ``BB[0]`` (step 4)."""
    p = _points(points, "points")
    bb = np.asarray(bb, dtype=np.float64)
    hi = bb[0] + (np.floor((bb[1] - bb[0]) / cell) + 1) * cell
    return ((p >= bb[0]) & (p < hi)).all(axis=1)


def _stats(d: np.ndarray, max_dist: float) -> tuple[float, float, int]:
    used = d[d < max_dist]
    if not len(used):
        return math.nan, math.nan, 0
    return float(used.mean()), float(np.median(used)), int(len(used))


def evaluate_dtu(
    pred,
    gt,
    obs: ObservationMask,
    plane,
    min_spacing: float = DTU_MIN_SPACING,
    max_dist: float = DTU_MAX_DIST,
    seed: int = 0,
) -> dict:
    """DTU's accuracy / completeness / overall of a predicted cloud (module docstring), in mm.

    Args:
        pred: (P, 3) predicted points (before thinning). gt: (G, 3) ``stl{scan:03d}_total.ply``.
        obs: the scan's observation mask. plane: its ground plane ``P`` (4,).
        min_spacing: thinning spacing (0.2). max_dist: outlier cap (20). seed: the thinning order.

    Returns:
        dict: ``accuracy``, ``completeness``, ``overall`` (NaN when nothing is below the cap),
        ``accuracy_median``, ``completeness_median``, and counts ``n_pred`` (input), ``n_pred_reduced``
        (after thinning), ``n_pred_in_mask`` (in an observed voxel), ``n_pred_used`` (in the mask and the
        search grid, below the cap), ``n_gt``, ``n_gt_above_plane``, ``n_gt_used`` (above the plane, in the
        search grid, below the cap); ``min_spacing``, ``max_dist``, ``seed``.
    """
    if not max_dist > 0:
        raise InputError(f"max_dist must be > 0, got {max_dist}")
    p_all = _points(pred, "prediction")
    g = _points(gt, "ground truth")
    p = p_all[greedy_downsample(p_all, min_spacing, seed)]
    in_mask = observed(p, obs)  # the script's DataInMask
    above = above_plane(g, plane)  # StlAbovePlane
    p_used = in_mask & in_search_grid(p, obs.bb)  # outside MaxDistCP's grid: distance 60, excluded
    g_used = above & in_search_grid(g, obs.bb)
    d_acc = nearest_distances(p[p_used], g) if p_used.any() else np.zeros(0)
    d_comp = nearest_distances(g[g_used], p) if g_used.any() else np.zeros(0)
    acc, acc_med, n_acc = _stats(d_acc, max_dist)
    comp, comp_med, n_comp = _stats(d_comp, max_dist)
    return {
        "accuracy": acc,
        "completeness": comp,
        "overall": (acc + comp) / 2,
        "accuracy_median": acc_med,
        "completeness_median": comp_med,
        "n_pred": int(len(p_all)),
        "n_pred_reduced": int(len(p)),
        "n_pred_in_mask": int(in_mask.sum()),
        "n_pred_used": n_acc,
        "n_gt": int(len(g)),
        "n_gt_above_plane": int(above.sum()),
        "n_gt_used": n_comp,
        "min_spacing": float(min_spacing),
        "max_dist": float(max_dist),
        "seed": int(seed),
    }
