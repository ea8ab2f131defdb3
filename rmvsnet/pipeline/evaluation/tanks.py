"""The Tanks and Temples evaluation (the benchmark's ``python_toolbox/evaluation``), re-implemented on
numpy and Open3D. Units: the ground truth's (metres).

Steps, as the toolbox runs them for a scene with threshold τ:
    1. Pre-registration from trajectories: the camera centres of the reconstruction's trajectory (``.log``,
       camera-to-world) are matched one-to-one with the centres of the scene's reference COLMAP trajectory
       (``NAME_COLMAP_SfM.log``) mapped by the alignment ``NAME_trans.txt``; a similarity (rotation,
       translation, scale) is fitted by RANSAC over 6-camera samples with 0.2 (GT units) inlier distance.
       Here: closed-form least squares (Umeyama) per sample, refitted on the best sample's inliers until
       they settle;
       without a trajectory the reconstruction is taken to be in the reference COLMAP frame and the
       alignment matrix itself is the start. Trajectories of every video frame (more than 1600 poses)
       are subsampled with ``NAME_mapping_reference.txt``, as in the toolbox.
    2. Three ICP refinements (Open3D ``registration_icp``, point-to-point with scale, at most 20
       iterations, relative fitness/RMSE 1e-6), each on both clouds cropped to the crop volume after the
       current transform: voxel τ with max correspondence distance 80τ; voxel τ/2 with 20τ; no voxel
       downsampling (uniform thinning to at most 4 million points) with 2τ.
    3. Evaluation: both clouds cropped (``NAME.json``, an extruded polygon), voxel-downsampled at τ/2;
       precision = fraction of reconstruction points whose nearest GT point is closer than τ, recall =
       the same from GT to reconstruction, F = 2PR/(P+R).

Per-scene τ (:data:`TANKS_TAU`) is the toolbox's for the training scenes with public ground truth.
"""

from __future__ import annotations

import numpy as np

from rmvsnet.data.benchmarks import CropVolume
from rmvsnet.errors import InputError
from rmvsnet.pipeline.evaluation import _cloud, _points, nearest_distances, voxel_downsample

__all__ = ["TANKS_TAU", "crop_mask", "similarity_umeyama", "ransac_similarity", "trajectory_transform",
           "refine_alignment", "evaluate_tanks", "transform_points"]

#: The toolbox's per-scene τ (metres), training scenes.
TANKS_TAU = {"Barn": 0.01, "Caterpillar": 0.005, "Church": 0.025, "Courthouse": 0.025, "Ignatius": 0.003,
             "Meetingroom": 0.01, "Truck": 0.005}

#: Trajectory RANSAC: inlier distance (GT units), sample size, and the toolbox's sparse-trajectory limit.
RANSAC_DISTANCE = 0.2
RANSAC_SAMPLE = 6
FULL_TRAJECTORY_FRAMES = 1600
#: ICP stages: (voxel size / τ or None, max correspondence distance / τ).
ICP_STAGES = ((1.0, 80.0), (0.5, 20.0), (None, 2.0))
ICP_MAX_ITERATIONS = 20
ICP_MAX_POINTS = 4_000_000


def transform_points(points: np.ndarray, T: np.ndarray) -> np.ndarray:
    """``T`` (4, 4) applied to (N, 3) points: ``T[:3, :3] @ x + T[:3, 3]``."""
    return points @ T[:3, :3].T + T[:3, 3]


def crop_mask(points, volume: CropVolume) -> np.ndarray:
    """(N,) bool: inside the crop volume, i.e. ``axis_min ≤ x[axis] ≤ axis_max`` and the other two
    coordinates inside the polygon (even-odd rule).

    Example:
        >>> v = CropVolume(2, 0.0, 1.0, np.array([[0.0, 0], [2, 0], [2, 2], [0, 2]]))
        >>> crop_mask(np.array([[1.0, 1, 0.5], [3, 1, 0.5], [1, 1, 2]]), v).tolist()
        [True, False, False]
    """
    p = _points(points, "points")
    keep = [i for i in range(3) if i != volume.axis]
    u, v = p[:, keep[0]], p[:, keep[1]]
    poly = volume.polygon
    inside = np.zeros(len(p), dtype=bool)
    for k in range(len(poly)):  # crossing number: toggle for every edge a ray to +u crosses
        (u1, v1), (u2, v2) = poly[k], poly[(k + 1) % len(poly)]
        straddle = (v1 > v) != (v2 > v)
        with np.errstate(divide="ignore", invalid="ignore"):
            u_cross = u1 + (v - v1) * (u2 - u1) / (v2 - v1)
        inside ^= straddle & (u < u_cross)
    a = p[:, volume.axis]
    return inside & (a >= volume.axis_min) & (a <= volume.axis_max)


def _umeyama_batch(src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    """Least-squares similarities dst ≈ s·R·src + t for batches (B, K, 3) → (B, 4, 4)."""
    ms, md = src.mean(1, keepdims=True), dst.mean(1, keepdims=True)
    xs, xd = src - ms, dst - md
    cov = np.einsum("bki,bkj->bij", xd, xs) / src.shape[1]
    U, S, Vt = np.linalg.svd(cov)
    d = np.sign(np.linalg.det(U @ Vt))
    D = np.ones_like(S)
    D[:, 2] = np.where(d < 0, -1.0, 1.0)
    R = U @ (D[:, :, None] * Vt)
    var = (xs**2).sum((1, 2)) / src.shape[1]
    with np.errstate(divide="ignore", invalid="ignore"):
        s = (S * D).sum(1) / var
    s = np.where(np.isfinite(s), s, 0.0)
    T = np.zeros((len(src), 4, 4))
    T[:, :3, :3] = s[:, None, None] * R
    T[:, :3, 3] = md[:, 0] - np.einsum("bij,bj->bi", T[:, :3, :3], ms[:, 0])
    T[:, 3, 3] = 1
    return T


def similarity_umeyama(src, dst) -> np.ndarray:
    """The similarity (4, 4) minimising Σ |s·R·src_i + t − dst_i|² (Umeyama 1991), R a rotation.

    Example:
        >>> src = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]])
        >>> (similarity_umeyama(src, 2 * src + 1)[:3].round(6) + 0.0).tolist()
        [[2.0, 0.0, 0.0, 1.0], [0.0, 2.0, 0.0, 1.0], [0.0, 0.0, 2.0, 1.0]]
    """
    s, d = _points(src, "source points"), _points(dst, "target points")
    if s.shape != d.shape or len(s) < 3:
        raise InputError(f"a similarity needs ≥ 3 matched points, got {s.shape} and {d.shape}")
    return _umeyama_batch(s[None], d[None])[0]


def ransac_similarity(src, dst, threshold: float = RANSAC_DISTANCE, sample: int = RANSAC_SAMPLE,
                      iterations: int = 20000, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """RANSAC over matched points: the similarity with the most inliers (|T·src_i − dst_i| < threshold;
    ties: smaller inlier RMSE) among ``iterations`` random ``sample``-point fits, then refitted on its
    inliers until they no longer change (at most 10 refits).

    Returns:
        (T (4, 4), inlier mask (N,)).
    """
    s, d = _points(src, "source points"), _points(dst, "target points")
    n = len(s)
    if s.shape != d.shape or n < 3:
        raise InputError(f"trajectory registration needs ≥ 3 matched cameras, got {len(s)} and {len(d)}")
    k = min(sample, n)
    rng = np.random.default_rng(seed)
    best, best_key = None, (-1, 0.0)
    for b0 in range(0, iterations, 1000):
        B = min(1000, iterations - b0)
        idx = np.argsort(rng.random((B, n)), axis=1)[:, :k]  # k distinct cameras per sample
        T = _umeyama_batch(s[idx], d[idx])
        err = np.linalg.norm(np.einsum("bij,nj->bni", T[:, :3, :3], s) + T[:, None, :3, 3] - d, axis=-1)
        inl = err < threshold
        cnt = inl.sum(1)
        rmse = np.sqrt(np.where(inl, err**2, 0).sum(1) / np.maximum(cnt, 1))
        j = np.lexsort((rmse, -cnt))[0]
        key = (int(cnt[j]), -float(rmse[j]))
        if key > best_key:
            best_key, best = key, (T[j], inl[j])
    T, inl = best
    for _ in range(10):  # refit on the inliers until they stop changing
        if inl.sum() < 3:
            break
        T = _umeyama_batch(s[inl][None], d[inl][None])[0]
        new = np.linalg.norm(transform_points(s, T) - d, axis=1) < threshold
        if np.array_equal(new, inl):
            break
        inl = new
    return T, inl


def trajectory_transform(pred_poses: np.ndarray, reference_poses: np.ndarray, alignment: np.ndarray,
                         mapping: np.ndarray | None = None, seed: int = 0) -> tuple[np.ndarray, int]:
    """Step 1: the similarity taking the reconstruction's frame to the ground truth's.

    Args:
        pred_poses: (N, 4, 4) camera-to-world poses of the reconstruction's cameras, in the order of
            ``reference_poses`` (M, 4, 4) (the scene's ``NAME_COLMAP_SfM.log``).
        alignment: ``NAME_trans.txt`` (4, 4), reference COLMAP frame → GT.
        mapping: 0-based indices into ``pred_poses`` of the reference cameras, used when N > 1600.

    Returns:
        (T (4, 4), number of inlier cameras).
    """
    if len(pred_poses) > FULL_TRAJECTORY_FRAMES and mapping is not None:
        if mapping.max() >= len(pred_poses):
            raise InputError(f"the frame mapping names frame {mapping.max() + 1} of a {len(pred_poses)}-pose "
                             "trajectory")
        pred_poses = pred_poses[mapping]
    if len(pred_poses) != len(reference_poses):
        raise InputError(f"the trajectory has {len(pred_poses)} cameras and the reference {len(reference_poses)}; "
                         "expected the same cameras in the same order")
    ref_centres = transform_points(reference_poses[:, :3, 3], alignment)
    T, inl = ransac_similarity(pred_poses[:, :3, 3], ref_centres, seed=seed)
    return T, int(inl.sum())


def _icp(source: np.ndarray, target: np.ndarray, threshold: float) -> np.ndarray:
    import open3d as o3d

    reg = o3d.pipelines.registration
    result = reg.registration_icp(
        _cloud(source), _cloud(target), float(threshold), np.eye(4),
        reg.TransformationEstimationPointToPoint(with_scaling=True),
        reg.ICPConvergenceCriteria(relative_fitness=1e-6, relative_rmse=1e-6, max_iteration=ICP_MAX_ITERATIONS))
    return np.asarray(result.transformation)


def _uniform_thin(points: np.ndarray, limit: int = ICP_MAX_POINTS) -> np.ndarray:
    if len(points) <= limit:
        return points
    return points[:: int(round(len(points) / limit))]


def refine_alignment(pred, gt, init: np.ndarray, volume: CropVolume, tau: float) -> np.ndarray:
    """Step 2: three ICP stages from ``init`` (4, 4); returns the refined reconstruction → GT transform."""
    p, g = _points(pred, "prediction"), _points(gt, "ground truth")
    g_crop = g[crop_mask(g, volume)]
    T = np.asarray(init, dtype=np.float64)
    for voxel, dist in ICP_STAGES:
        s = transform_points(p, T)
        s = s[crop_mask(s, volume)]
        if len(s) < 3 or len(g_crop) < 3:
            raise InputError("fewer than 3 points inside the crop volume after alignment; is the trajectory the "
                             "reconstruction's?")
        if voxel is None:
            src, dst = _uniform_thin(s), _uniform_thin(g_crop)
        else:
            src, dst = voxel_downsample(s, voxel * tau), voxel_downsample(g_crop, voxel * tau)
        T = _icp(src, dst, dist * tau) @ T
    return T


def evaluate_tanks(pred, gt, volume: CropVolume, tau: float, transform: np.ndarray | None = None) -> dict:
    """Step 3: precision / recall / F at τ of ``pred`` (mapped by ``transform``) against ``gt``.

    Returns:
        dict: ``precision``, ``recall``, ``fscore``, ``tau``, ``n_pred``, ``n_gt`` (after crop and the
        τ/2 voxel downsampling).

    Example:
        >>> v = CropVolume(2, -1.0, 1.0, np.array([[-5.0, -5], [5, -5], [5, 5], [-5, 5]]))
        >>> g = np.stack(np.meshgrid(np.arange(10.0), np.arange(10.0), [0.0]), -1).reshape(-1, 3) - [4.5, 4.5, 0]
        >>> r = evaluate_tanks(g + [0, 0, 0.05], g, v, tau=0.1)
        >>> r["precision"], r["recall"], r["fscore"]
        (1.0, 1.0, 1.0)
    """
    if not tau > 0:
        raise InputError(f"tau must be > 0, got {tau}")
    p, g = _points(pred, "prediction"), _points(gt, "ground truth")
    if transform is not None:
        p = transform_points(p, np.asarray(transform, dtype=np.float64))
    p, g = p[crop_mask(p, volume)], g[crop_mask(g, volume)]
    if len(p):
        p = voxel_downsample(p, tau / 2)
    if len(g):
        g = voxel_downsample(g, tau / 2)
    if len(p) and len(g):
        precision = float((nearest_distances(p, g) < tau).mean())
        recall = float((nearest_distances(g, p) < tau).mean())
    else:
        precision = recall = 0.0
    f = 2 * precision * recall / (precision + recall) if precision + recall > 0 else 0.0
    return {"precision": precision, "recall": recall, "fscore": f, "tau": float(tau),
            "n_pred": int(len(p)), "n_gt": int(len(g))}
