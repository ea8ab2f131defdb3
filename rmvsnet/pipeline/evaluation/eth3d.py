"""ETH3D's multi-view evaluation (the benchmark's ``ETH3DMultiViewEvaluation`` program), re-implemented in
numpy and scipy. Units: metres. Tolerance-based, at the listed tolerances (1, 2, 5, 10, 20, 50 cm).

Definitions, as the program computes them:
    * Scans: each laser scan (a PLY of the MeshLab project) is in its scanner's frame (scanner at the
      origin); ``MLMatrix44`` maps it to the global frame.
    * Completeness at tolerance t: a scan point (all scans merged, global frame) is complete when a
      reconstruction point lies within t (distance ≤ t).
    * Accuracy at t, with free-space reasoning per scan: a scan point's beam is the ray from the scanner
      through it (both directions past the point), of radius ``beam_start_radius + r · tan(divergence)`` at
      the reconstruction point's range r. A reconstruction point inside some beam (and on the scanner's
      side of the origin) is accurate at t if it is within t of that beam's scan point; otherwise it is
      inaccurate if it lies in front of a scan point whose beam contains it (space the laser saw through),
      and unobserved if not (ignored). Any scan making it accurate wins over any making it inaccurate.
    * Density normalisation: the scores are averaged over voxels (``voxel_size`` 1 cm) of two grids shifted
      by half a voxel: per voxel the fraction of complete (resp. accurate among accurate + inaccurate)
      points, then the mean over all voxels of both grids (for accuracy, over voxels with an observed
      point). Voxel of x: ``floor(x / voxel_size + shift)``.
    * F1 = 2·accuracy·completeness / (accuracy + completeness), 0 when both are 0.
"""

from __future__ import annotations

import math

import numpy as np

from rmvsnet.errors import InputError
from rmvsnet.pipeline.evaluation import _points, nearest_distances
from rmvsnet.pipeline.evaluation.tanks import transform_points

__all__ = ["ETH3D_TOLERANCES", "ETH3D_VOXEL", "BEAM_START_RADIUS", "BEAM_DIVERGENCE_DEG", "eth3d_completeness",
           "eth3d_accuracy", "evaluate_eth3d"]

#: The benchmark's tolerances (metres).
ETH3D_TOLERANCES = (0.01, 0.02, 0.05, 0.1, 0.2, 0.5)
#: Voxel size of the density normalisation (metres).
ETH3D_VOXEL = 0.01
#: Laser beam radius at the scanner (metres) and half-angle divergence (degrees), the program's defaults.
BEAM_START_RADIUS = 0.5 * 0.00225
BEAM_DIVERGENCE_DEG = 0.011
_SHIFTS = (0.0, 0.5)


def _tolerances(tolerances) -> np.ndarray:
    t = np.sort(np.asarray(tolerances, dtype=np.float64).ravel())
    if not len(t) or not (t > 0).all() or not np.isfinite(t).all():
        raise InputError(f"tolerances must be positive numbers, got {list(tolerances)}")
    return t


def _voxel_mean(points: np.ndarray, good: np.ndarray, valid: np.ndarray, voxel: float) -> np.ndarray:
    """Mean over voxels of two shifted grids of good/valid counts per voxel, per tolerance.

    good, valid: (N, T) bool. Voxels without a valid point are skipped."""
    total = np.zeros(good.shape[1])
    cells = np.zeros(good.shape[1])
    for shift in _SHIFTS:
        keys = np.floor(points / voxel + shift).astype(np.int64)
        _, inv = np.unique(keys, axis=0, return_inverse=True)
        inv = inv.ravel()
        m = inv.max() + 1 if len(inv) else 0
        for t in range(good.shape[1]):
            g = np.bincount(inv, weights=good[:, t], minlength=m)
            v = np.bincount(inv, weights=valid[:, t], minlength=m)
            ok = v > 0
            total[t] += (g[ok] / v[ok]).sum()
            cells[t] += ok.sum()
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(cells > 0, total / np.maximum(cells, 1), 0.0)


def eth3d_completeness(scans_global: np.ndarray, reconstruction: np.ndarray, tolerances=ETH3D_TOLERANCES,
                       voxel: float = ETH3D_VOXEL) -> np.ndarray:
    """(T,) completeness per tolerance (module docstring). scans_global: (S, 3) merged scan points."""
    t = _tolerances(tolerances)
    s = _points(scans_global, "scan points")
    r = _points(reconstruction, "reconstruction")
    d = nearest_distances(s, r)
    complete = d[:, None] <= t[None]
    return _voxel_mean(s, complete, np.ones_like(complete), voxel)


def _beam_pairs(rec_local: np.ndarray, scan: np.ndarray, beam_start: float, tan_div: float):
    """Pairs (reconstruction i, scan point j) with the reconstruction point inside scan point j's beam and
    on the scanner's side (along ≥ 0), all in the scanner's frame."""
    from scipy.spatial import cKDTree

    rng = np.linalg.norm(rec_local, axis=1)
    rs = np.linalg.norm(scan, axis=1)
    ok_r, ok_s = rng > 0, rs > 0
    u = scan[ok_s] / rs[ok_s, None]
    scan_idx = np.flatnonzero(ok_s)
    rec_idx = np.flatnonzero(ok_r)
    beam = beam_start + rng[ok_r] * tan_div
    sin_max = np.minimum(beam / rng[ok_r], 1.0)
    # angle θ ≤ asin(beam / r) ⇔ chord |û − p̂| ≤ 2 sin(θ/2); a little slack, exact test below
    chord = 2 * np.sin(np.arcsin(sin_max) / 2) * (1 + 1e-6) + 1e-12
    lists = cKDTree(u).query_ball_point(rec_local[ok_r] / rng[ok_r, None], chord, return_sorted=False)
    lens = np.fromiter(map(len, lists), dtype=np.int64, count=len(lists))
    j = np.fromiter((x for lst in lists for x in lst), dtype=np.int64, count=int(lens.sum()))
    i = np.repeat(np.arange(len(lists)), lens)
    p = rec_local[rec_idx[i]]
    along = (u[j] * p).sum(1)
    ray2 = (p**2).sum(1) - along**2
    inside = (along >= 0) & (ray2 <= (beam[i]) ** 2)
    return rec_idx[i[inside]], scan_idx[j[inside]], along[inside]


def eth3d_accuracy(scans: list[tuple[np.ndarray, np.ndarray]], reconstruction: np.ndarray,
                   tolerances=ETH3D_TOLERANCES, voxel: float = ETH3D_VOXEL,
                   beam_start_radius: float = BEAM_START_RADIUS,
                   beam_divergence_deg: float = BEAM_DIVERGENCE_DEG) -> tuple[np.ndarray, np.ndarray]:
    """Accuracy per tolerance (module docstring).

    Args:
        scans: per scan (points (S_k, 3) in the scanner's frame, global_T_scan (4, 4)).
        reconstruction: (N, 3) global frame.

    Returns:
        ((T,) accuracy, (N, T) int8 class per point and tolerance: 1 accurate, 0 inaccurate, −1 unobserved).
    """
    t = _tolerances(tolerances)
    r = _points(reconstruction, "reconstruction")
    n, nt = len(r), len(t)
    first_ok = np.full(n, nt, dtype=np.int64)  # index of the smallest tolerance making it accurate
    in_front = np.zeros(n, dtype=bool)
    tan_div = math.tan(math.radians(beam_divergence_deg))
    for pts, T in scans:
        s = _points(pts, "scan points")
        R, c = T[:3, :3], T[:3, 3]
        local = (r - c) @ np.linalg.inv(R).T  # global → scan frame
        i, j, along = _beam_pairs(local, s, beam_start_radius, tan_div)
        d2 = ((s[j] - local[i]) ** 2).sum(1)
        k = np.searchsorted(t**2, d2, side="left")  # first tolerance with t² ≥ d²
        np.minimum.at(first_ok, i, k)
        in_front[i[along < np.linalg.norm(s[j], axis=1)]] = True
    idx = np.arange(nt)[None]
    accurate = idx >= first_ok[:, None]
    inaccurate = ~accurate & in_front[:, None]
    cls = np.where(accurate, 1, np.where(inaccurate, 0, -1)).astype(np.int8)
    return _voxel_mean(r, accurate, accurate | inaccurate, voxel), cls


def evaluate_eth3d(reconstruction, scans: list[tuple[np.ndarray, np.ndarray]], tolerances=ETH3D_TOLERANCES,
                   voxel: float = ETH3D_VOXEL, beam_start_radius: float = BEAM_START_RADIUS,
                   beam_divergence_deg: float = BEAM_DIVERGENCE_DEG) -> dict:
    """ETH3D's accuracy, completeness and F1 per tolerance.

    Args:
        reconstruction: (N, 3) global frame. scans: per scan (points in the scanner's frame, global_T_scan).

    Returns:
        dict: ``tolerances`` (sorted), ``accuracy``, ``completeness``, ``f1`` (lists, one per tolerance),
        ``n_pred``, ``n_gt`` (scan points), ``voxel``.
    """
    t = _tolerances(tolerances)
    r = _points(reconstruction, "reconstruction")
    if not scans:
        raise InputError("the ground truth lists no scans")
    merged = np.concatenate([transform_points(_points(p, "scan points"), T) for p, T in scans])
    comp = eth3d_completeness(merged, r, t, voxel)
    acc, _ = eth3d_accuracy(scans, r, t, voxel, beam_start_radius, beam_divergence_deg)
    f1 = np.where(acc + comp > 0, 2 * acc * comp / np.where(acc + comp > 0, acc + comp, 1), 0.0)
    return {"tolerances": t.tolist(), "accuracy": acc.tolist(), "completeness": comp.tolist(), "f1": f1.tolist(),
            "n_pred": int(len(r)), "n_gt": int(len(merged)), "voxel": float(voxel)}
