"""``generate_scene``: render a synthetic scene with exact ground truth into the plain scene layout."""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import open3d as o3d
import torch

from rmvsnet.data.io import CamFile, atomic_path, read_cam, write_cam, write_image, write_pair, write_pfm, write_text
from rmvsnet.data.synthetic.render import apply_photometric, render_view, rowmul, sample_photometric, shade_points
from rmvsnet.data.synthetic.scenes import (
    KINDS,
    STREAM_GT,
    STREAM_PHOTOMETRIC,
    SyntheticScene,
    build_scene,
    make_cameras,
    scene_rng,
)
from rmvsnet.errors import InputError
from rmvsnet.geometry.view_selection import select_source_views, view_selection_scores

__all__ = ["generate_scene", "surface_samples", "point_visibility", "depth_range", "describe_scene", "DEFAULTS",
           "render_memory_bytes"]

DEFAULTS = {
    "photometric_jitter": 1.0,  # 0/False: identical camera response in every view; 1/True: modest variation
    "image_format": "png",  # or "jpg"
    "jpeg_quality": 90,
    "supersample": 2,  # sub-pixel rays per axis for the colour (depth is always at the pixel centre)
    "shadows": True,
    "num_sources": 10,  # source views kept per view in pair.txt
    "gt_samples": 1_000_000,  # at most this many area-uniform candidate samples on all surfaces ...
    "gt_min_views": 2,  # ... of which those seen by at least this many views ...
    "gt_points": 100_000,  # ... are kept (at most this many, a random subset) in gt.ply and score the views
    "score_budget": 5e7,  # view scores use every k-th GT point so that points × views² stays below this
    "depth_quantile": 0.0005,  # depth range from these GT-depth quantiles (each tail) ...
    "depth_margin": 0.02,  # ... widened by this relative margin
    "unit_scale": 1.0,  # multiply every length (e.g. 1000 for millimetres)
    "texture_scale": 1.0,  # multiply every texture's wavelength (appearance only)
    "baseline_scale": 1.0,  # multiply the spacing of neighbouring cameras
}
_VIS_EPS = 1e-3  # relative slack at the end of a visibility ray (the sample lies on the surface it ends on)
#: peak bytes of :func:`generate_scene` per sub-pixel ray of one view (its rays, hits, shading and textures)
#: and what does not grow with the size (the scene, the GT samples): measured peak RSS − start, 2 views, 1000
#: GT points: 132 MiB at 320x256 x2², 437 MiB at 640x512 x2², 1466 MiB at 640x512 x4² (274-326 B a ray)
RENDER_BYTES_PER_RAY = 400
RENDER_BYTES_FIXED = 64 * 2**20


def render_memory_bytes(size: tuple[int, int], supersample: int = 2) -> int:
    """Estimated peak bytes of :func:`generate_scene` at ``size`` (W, H): views are rendered one at a time,
    so the peak grows with the sub-pixel rays of one view, W·H·supersample², not with the number of views.

    Example:
        >>> render_memory_bytes((640, 512), 4) / 2**30 > 1.4  # 1466 MiB measured
        True
    """
    W, H = size
    return int(RENDER_BYTES_FIXED + RENDER_BYTES_PER_RAY * W * H * int(supersample) ** 2)


def _triangle_table(scene: SyntheticScene) -> dict:
    """All triangles of the scene with their area CDF, owners and face normals (cached on the scene)."""
    table = getattr(scene, "_triangle_table", None)
    if table is None:
        tris = np.concatenate([o.vertices[o.triangles] for o in scene.objects])  # (T, 3, 3)
        cross = np.cross(tris[:, 1] - tris[:, 0], tris[:, 2] - tris[:, 0])
        area = 0.5 * np.linalg.norm(cross, axis=1)
        table = {
            "tris": tris,
            "cdf": np.cumsum(area),
            "normals": cross / np.linalg.norm(cross, axis=1, keepdims=True).clip(1e-18),
            "owner": np.concatenate([np.full(len(o.triangles), k) for k, o in enumerate(scene.objects)]),
            "local": np.concatenate([np.arange(len(o.triangles)) for o in scene.objects]),
        }
        scene._triangle_table = table
    return table


def surface_samples(scene: SyntheticScene, num: int, rng: np.random.Generator) -> tuple[np.ndarray, ...]:
    """Area-uniform random samples on all meshes: points (P, 3), unit normals (P, 3) (interpolated
    vertex normals on smooth objects, as rendered; face normals elsewhere) and object ids (P,)."""
    tab = _triangle_table(scene)
    cdf = tab["cdf"]
    idx = np.minimum(np.searchsorted(cdf, rng.random(num) * cdf[-1], side="right"), len(cdf) - 1)
    r1, r2 = rng.random(num), rng.random(num)
    s = np.sqrt(r1)
    w = np.stack([1 - s, s * (1 - r2), s * r2], 1)  # uniform barycentric weights
    t = tab["tris"][idx]
    pts = np.einsum("pk,pkj->pj", w, t)
    n = tab["normals"][idx]
    owner = tab["owner"][idx]
    for k, o in enumerate(scene.objects):
        if not o.smooth:
            continue
        sel = owner == k
        if sel.any():
            vn = o.vertex_normals[o.triangles[tab["local"][idx[sel]]]]  # (n, 3, 3)
            nk = np.einsum("pk,pkj->pj", w[sel], vn)
            n[sel] = nk / np.linalg.norm(nk, axis=1, keepdims=True).clip(1e-18)
    return pts, n, owner


def point_visibility(rc: o3d.t.geometry.RaycastingScene, points: np.ndarray, K: np.ndarray, E: np.ndarray,
                     size: tuple[int, int]) -> np.ndarray:
    """(V, P) bool: sample p is inside view v's image, in front of it and not occluded.

    Inside means the projection lies in ``(−0.5, W − 0.5) × (−0.5, H − 0.5)`` (the pixel areas, centres
    at integers). A sample is occluded when the segment from the camera centre to it hits any surface
    before ``1 − 1e-3`` of its length.
    """
    W, H = size
    vis = np.zeros((E.shape[0], points.shape[0]), dtype=bool)
    for v, Ev in enumerate(E):
        P = K @ Ev[:3]  # (3, 4) projection; its third row gives the z-depth since K's last row is (0, 0, 1)
        x = rowmul(points, P[:, :3].T) + P[:, 3]
        z = x[:, 2]
        inside = (z > 0) & (x[:, 0] > -0.5 * z) & (x[:, 0] < (W - 0.5) * z) & (x[:, 1] > -0.5 * z) \
            & (x[:, 1] < (H - 0.5) * z)
        idx = np.nonzero(inside)[0]
        if idx.size == 0:
            continue
        c = -Ev[:3, :3].T @ Ev[:3, 3]
        rays = np.concatenate([np.broadcast_to(c, (idx.size, 3)), points[idx] - c], 1).astype(np.float32)
        occ = rc.test_occlusions(o3d.core.Tensor(rays), 0.0, 1.0 - _VIS_EPS).numpy()
        vis[v, idx[~occ]] = True
    return vis


def _gt_samples(scene, rc, K, E, size, rng, num_points, max_candidates, min_views):
    """Draw candidates in rounds until ``num_points`` are seen by ``min_views`` views (or candidates run out);
    after the first round, each round's size follows the kept fraction observed so far."""
    parts, drawn, kept = [], 0, 0
    n = max(1000, min(max_candidates, num_points))
    while drawn < max_candidates and kept < num_points:
        n = min(n, max_candidates - drawn)
        pts, normals, owner = surface_samples(scene, n, rng)
        vis = point_visibility(rc, pts, K, E, size)
        keep = vis.sum(0) >= min_views
        parts.append((pts[keep], normals[keep], owner[keep], vis[:, keep]))
        drawn += n
        kept += int(keep.sum())
        frac = max(kept / drawn, 1e-3)
        n = max(1000, int(1.2 * (num_points - kept) / frac))
    pts, normals, owner = (np.concatenate([p[i] for p in parts]) for i in range(3))
    vis = np.concatenate([p[3] for p in parts], axis=1)
    if pts.shape[0] > num_points:
        sel = np.sort(rng.choice(pts.shape[0], num_points, replace=False))
        pts, normals, owner, vis = pts[sel], normals[sel], owner[sel], vis[:, sel]
    return pts, normals, owner, vis


def depth_range(depth: np.ndarray, quantile: float = 0.0005, margin: float = 0.02) -> tuple[float, float] | None:
    """(d_min, d_max) holding all but ``2·quantile`` of the valid depths, widened by ``margin``; None if empty.

    Example:
        >>> depth_range(np.array([[0.0, 1.0], [2.0, 4.0]]), 0.0, 0.0)
        (1.0, 4.0)
    """
    d = depth[depth > 0]
    if d.size == 0:
        return None
    lo, hi = np.quantile(d.astype(np.float64), [quantile, 1 - quantile])
    return float(lo * (1 - margin)), float(hi * (1 + margin))


def _write_image(path: Path, img: np.ndarray, quality: int) -> None:
    """PNG at zlib level 1 (several times faster to encode than the default, same pixels) or JPEG."""
    if path.suffix != ".png":
        write_image(path, img, quality=quality)
        return
    from PIL import Image

    a = img if img.dtype == np.uint8 else (np.clip(img, 0, 1) * 255 + 0.5).astype(np.uint8)
    with atomic_path(path) as tmp:
        Image.fromarray(a).save(tmp, format="PNG", compress_level=1)


def _options(options: dict) -> dict:
    unknown = sorted(set(options) - set(DEFAULTS))
    if unknown:
        raise InputError(f"unknown option(s) {', '.join(unknown)}; expected some of {', '.join(DEFAULTS)}")
    opt = {**DEFAULTS, **options}
    pj = opt["photometric_jitter"]
    opt["photometric_jitter"] = float(pj) if not isinstance(pj, bool) else (1.0 if pj else 0.0)
    fmt = str(opt["image_format"]).lower().lstrip(".")
    fmt = "jpg" if fmt == "jpeg" else fmt
    if fmt not in ("png", "jpg"):
        raise InputError(f"image_format must be 'png' or 'jpg', got {opt['image_format']!r}")
    opt["image_format"] = fmt
    if int(opt["supersample"]) < 1:
        raise InputError(f"supersample must be >= 1, got {opt['supersample']}")
    if int(opt["gt_points"]) < 1 or int(opt["gt_samples"]) < 1:
        raise InputError(f"gt_points and gt_samples must be >= 1, got {opt['gt_points']}, {opt['gt_samples']}")
    for key in ("unit_scale", "texture_scale", "baseline_scale"):
        if not float(opt[key]) > 0:
            raise InputError(f"{key} must be > 0, got {opt[key]}")
    return opt


def generate_scene(
    out: str | os.PathLike,
    seed: int = 0,
    num_views: int = 5,
    size: tuple[int, int] = (320, 256),
    kind: str = "ring",
    num_depth: int = 128,
    **options,
) -> Path:
    """Render a synthetic scene with exact ground truth into the plain scene layout.

    Writes (every file atomically; same arguments → byte-identical files)::

        OUT/images/{v:08d}.png|jpg   rendered view (photometric variation per view)
        OUT/cams/{v:08d}_cam.txt     K, world→camera E, DEPTH_MIN DEPTH_INTERVAL DEPTH_NUM DEPTH_MAX
        OUT/depths/{v:08d}.pfm       GT z-depth at pixel centres, 0 = background
        OUT/masks/{v:08d}.png        GT valid mask (255 = surface)
        OUT/gt.ply                   GT surface samples seen by >= gt_min_views views, colours and normals
        OUT/synth.json               parameters and per-view depth ranges
        OUT/pair.txt                 sources ranked by the MVSNet view score over the GT samples (last)

    Args:
        out: output folder (created).
        seed: scene seed (>= 0). Layout, cameras, photometric variation and GT sampling draw from
            separate streams of it.
        num_views: number of views (>= 2).
        size: (W, H) in pixels.
        kind: ``"ring"`` (DTU-like inward ring), ``"walk"`` (street walk-through, wide depth range),
            ``"stereo"`` (rectified sideways-translated cameras, small baseline), or one of the families
            ``"objects"``, ``"wide"``, ``"lowtex"``, ``"repeat"`` (:mod:`rmvsnet.data.synthetic.scenes`).
        num_depth: DEPTH_NUM written into the cams.
        **options: see :data:`DEFAULTS` (``photometric_jitter``, ``image_format``, ``supersample``, ...).

    Returns:
        ``Path(out)``.

    Example:
        >>> import tempfile
        >>> p = generate_scene(tempfile.mkdtemp(), seed=0, num_views=2, size=(32, 24), gt_samples=2000)
        >>> sorted(q.name for q in p.iterdir())
        ['cams', 'depths', 'gt.ply', 'images', 'masks', 'pair.txt', 'synth.json']
    """
    if kind not in KINDS:
        raise InputError(f"kind must be one of {', '.join(KINDS)}, got {kind!r}")
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise InputError(f"seed must be a non-negative integer, got {seed!r}")
    try:
        W, H = (int(x) for x in size)
    except (TypeError, ValueError):
        raise InputError(f"size must be (W, H), got {size!r}") from None
    if W < 8 or H < 8:
        raise InputError(f"size must be at least 8x8 pixels, got {W}x{H}")
    if int(num_views) < 2:
        raise InputError(f"num_views must be >= 2, got {num_views}")
    if int(num_depth) < 2:
        raise InputError(f"num_depth must be >= 2, got {num_depth}")
    opt = _options(options)
    out = Path(out)
    V = int(num_views)

    scene = build_scene(int(seed), kind, unit_scale=float(opt["unit_scale"]),
                        texture_scale=float(opt["texture_scale"]))
    rc = scene.raycasting_scene()
    K, E = make_cameras(scene, V, (W, H), baseline_scale=float(opt["baseline_scale"]))
    prng = scene_rng(int(seed), kind, STREAM_PHOTOMETRIC)
    ext = opt["image_format"]

    ranges = []
    for v in range(V):
        r = render_view(scene, rc, K, E[v], (W, H), supersample=int(opt["supersample"]), shadows=bool(opt["shadows"]))
        params = sample_photometric(prng, opt["photometric_jitter"])
        img = apply_photometric(r.image, params, prng)
        stem = f"{v:08d}"
        _write_image(out / "images" / f"{stem}.{ext}", img, int(opt["jpeg_quality"]))
        write_pfm(out / "depths" / f"{stem}.pfm", r.depth)
        _write_image(out / "masks" / f"{stem}.png", (r.mask * 255).astype(np.uint8), 0)
        ranges.append(depth_range(r.depth, float(opt["depth_quantile"]), float(opt["depth_margin"])))

    # views that see no surface get the range of the scene's bounding box
    lo, hi = scene.bounds()
    corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
    for v in range(V):
        if ranges[v] is None:
            z = rowmul(corners, E[v, :3, :3].T)[:, 2] + E[v, 2, 3]
            ranges[v] = (max(float(z.min()), 1e-3 * float(z.max())), float(z.max()))
        dmin, dmax = ranges[v]
        write_cam(out / "cams" / f"{v:08d}_cam.txt",
                  CamFile(E[v], K, dmin, (dmax - dmin) / (int(num_depth) - 1), int(num_depth), dmax))

    # GT samples: colours from the un-jittered shading, visibility by raycasting
    grng = scene_rng(int(seed), kind, STREAM_GT)
    pts, normals, owner, vis = _gt_samples(scene, rc, K, E, (W, H), grng, int(opt["gt_points"]),
                                           int(opt["gt_samples"]), int(opt["gt_min_views"]))
    centers = np.stack([-Ev[:3, :3].T @ Ev[:3, 3] for Ev in E])
    colors = shade_points(scene, pts, normals, owner, bool(opt["shadows"]))
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    pcd.colors = o3d.utility.Vector3dVector(np.clip(colors, 0, 1).astype(np.float64))
    pcd.normals = o3d.utility.Vector3dVector(normals)
    with atomic_path(out / "gt.ply") as tmp:
        if not o3d.io.write_point_cloud(str(tmp), pcd, write_ascii=False, compressed=False, print_progress=False):
            raise OSError(f"open3d could not write {tmp}")

    # the score costs O(V² P): beyond the budget, score every k-th GT point (k is recorded in synth.json)
    stride = max(1, int(np.ceil(pts.shape[0] * V * V / float(opt["score_budget"]))))
    scores = view_selection_scores(torch.from_numpy(pts[::stride]), torch.from_numpy(centers),
                                   torch.from_numpy(vis[:, ::stride]))
    info = {
        "generator": "rmvsnet.data.synthetic",
        "seed": int(seed), "kind": kind, "num_views": V, "size": [W, H], "num_depth": int(num_depth),
        "options": opt, "light_dir": scene.light_dir.tolist(), "ambient": scene.ambient,
        "gt_points": int(pts.shape[0]),
        "score_point_stride": stride,
        "depth_ranges": [[float(a), float(b)] for a, b in ranges],
    }
    write_text(out / "synth.json", json.dumps(info, indent=1) + "\n")

    pairs = select_source_views(scores, int(opt["num_sources"]))
    write_pair(out / "pair.txt", {v: pairs[v] for v in range(V)})
    return out


def describe_scene(path: str | os.PathLike) -> str:
    """One-line summary of a generated scene: path, views, size, depth range over all views.

    Example:
        >>> import tempfile
        >>> p = generate_scene(tempfile.mkdtemp(), num_views=2, size=(32, 24), gt_samples=2000)
        >>> "2 views" in describe_scene(p)
        True
    """
    path = Path(path)
    info_path = path / "synth.json"
    try:
        info = json.loads(info_path.read_text())
    except FileNotFoundError:
        raise InputError("no synth.json; expected a folder written by generate_scene", info_path) from None
    cams = [read_cam(path / "cams" / f"{v:08d}_cam.txt") for v in range(info["num_views"])]
    dmin = min(c.depth_min for c in cams)
    dmax = max(c.depth_max for c in cams)
    W, H = info["size"]
    return (f"{path}: {info['num_views']} views ({info['kind']}, seed {info['seed']}, {W}x{H}), "
            f"depth {dmin:.4g}..{dmax:.4g}, {info['gt_points']} GT points")
