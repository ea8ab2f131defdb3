"""A dense photo-consistency check of an SfM model: do its cameras let the photos be matched densely?

Each registered photo is swept, at low resolution (longer side :data:`LONG_SIDE` px), against its best
neighbours (most shared 3D points) with the project's windowed-ZNCC plane sweep
(:class:`rmvsnet.models.ZNCCSweep`), on inverse-depth planes spanning the depths of the photo's own
triangulated points. Two per-photo figures come out (:func:`photo_consistency`): ``matched``, the fraction of
pixels whose best mean ZNCC over the neighbours reaches :data:`ZNCC_MIN`, and ``consistent``, the fraction
whose winning depth agrees, projected into a neighbour, with that neighbour's own winning depth (a
forward-backward check, :func:`rmvsnet.geometry.geometric_consistency`). Wrong relative poses make both fall:
the true surface point no longer lands on the same texture in every neighbour, and the depths that win by
chance disagree between photos. Unlike the verified-match score (:func:`rmvsnet.pipeline.sfm.score_model`),
no SIFT match votes (the model's points only pick the neighbours and the depth range), so false pairs from a
repeated texture do not: on a tuning scene of objects whose calibrated global model is mirrored, that model
explains 80 % of the verified matches against 76 % for the right one, but matches 53 % of the pixels densely
against 61 %. It is not a ranking of sound models (their differences reach 7 points either way), which is why
:func:`rmvsnet.pipeline.sfm._choose_photo` only uses it between models that disagree grossly, past a margin.
Cost: 2-4 s per 8-photo model on one core (docs/RESULTS.md).

Lens distortion: the candidates are SIMPLE_RADIAL; each low-resolution photo is undistorted to the pinhole
camera with the same focal length and principal point (one remap, through COLMAP's own projection), which
costs little and leaves the score independent of how large the estimated radial term is.

Convention: cameras in COLMAP's model (world→camera), converted to the project's integer pixel-centre
convention at the working resolution (:func:`rmvsnet.geometry.intrinsics_scale`).
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from rmvsnet.geometry import depth_hypotheses, geometric_consistency, intrinsics_scale
from rmvsnet.geometry._checks import check_shape
from rmvsnet.models.zncc_sweep import ZNCCSweep

__all__ = ["PhotoScore", "low_res_photo", "model_photo_score", "model_views", "photo_consistency"]

#: The working resolution's longer side, planes and neighbours (chosen on the tuning scenes, docs/RESULTS.md:
#: with 2 neighbours a mirrored model of objects scored as high as the right one; 160 px / 48 planes separated
#: the models no better than 128 / 32 at three times the cost)
LONG_SIDE = 128  # px
NUM_DEPTH = 32  # inverse-depth planes per photo
NUM_NEIGHBOURS = 4  # photos swept against each reference (most shared 3D points)
MIN_SHARED_POINTS = 10  # fewer shared points: not a neighbour
ZNCC_WINDOW = 7
ZNCC_MIN = 0.5  # a pixel is matched when its best mean ZNCC over the neighbours reaches this
DEPTH_PERCENTILES = (2.0, 98.0)  # of the photo's triangulated points' depths
DEPTH_MARGIN = 1.25  # the plane range: [z_lo / margin, z_hi * margin]
CONSISTENT_PX = 1.0  # forward-backward reprojection tolerance at the working resolution
CONSISTENT_PLANES = 2.0  # depth tolerance, in inverse-depth plane intervals


def photo_consistency(
    images: torch.Tensor,
    K: torch.Tensor,
    E: torch.Tensor,
    depth_range: torch.Tensor,
    neighbours: torch.Tensor,
    num_depth: int = NUM_DEPTH,
    window: int = ZNCC_WINDOW,
    zncc_min: float = ZNCC_MIN,
) -> dict[str, torch.Tensor]:
    """Per-view dense photo-consistency of a set of cameras (module docstring).

    Args:
        images: (V, 3, H, W) photos in [0, 1], undistorted (pinhole), at the working resolution.
        K: (V, 3, 3) intrinsics at that resolution (integer pixel centres). E: (V, 4, 4) world→camera.
        depth_range: (V, 2) plane range (d_min, d_max) per view, 0 < d_min < d_max.
        neighbours: (V, k) long, the views each view is swept against, ``-1`` for none; a view with no
            neighbour scores 0.
        num_depth: inverse-depth planes. window: ZNCC box. zncc_min: a pixel's best mean ZNCC to count as matched.

    Returns:
        dict of (V,) tensors: ``matched`` (fraction of pixels whose best mean ZNCC over the neighbours is at
        least ``zncc_min``), ``consistent`` (fraction of pixels whose winning depth passes the forward-backward
        check against at least one neighbour's winning depth: :data:`CONSISTENT_PX` px, and
        :data:`CONSISTENT_PLANES` plane intervals in inverse depth), ``zncc`` (mean best ZNCC); and ``depth``
        and ``best`` (V, H, W), each view's winning depth and its mean ZNCC (−1 where no neighbour sees it).

    Example:
        >>> V, H, W = 2, 24, 32
        >>> img = torch.rand(1, 3, H, W).expand(V, 3, H, W)
        >>> K = torch.tensor([[30.0, 0, 15.5], [0, 30.0, 11.5], [0, 0, 1]]).expand(V, 3, 3)
        >>> E = torch.eye(4).repeat(V, 1, 1)
        >>> out = photo_consistency(img, K, E, torch.tensor([[1.0, 4.0]] * V), torch.tensor([[1], [0]]),
        ...                         num_depth=8)
        >>> out["matched"].shape, bool((out["matched"] > 0.9).all())  # identical cameras: every plane matches
        (torch.Size([2]), True)
    """
    check_shape(images, ["V", 3, "H", "W"], "images")
    V, _, H, W = images.shape
    check_shape(K, [V, 3, 3], "K")
    check_shape(E, [V, 4, 4], "E")
    check_shape(depth_range, [V, 2], "depth_range")
    check_shape(neighbours, [V, "k"], "neighbours")
    # planes in the sweep's chunks of 8: with all 48 planes of 8 views in one call (384 warps) the scores
    # came out different from those of one view at a time (docs/RESULTS.md); at 8 they are the same
    sweep = ZNCCSweep(window=window, scale=1.0)
    dtype = images.dtype
    K, E, depth_range = K.to(dtype), E.to(dtype), depth_range.to(dtype)
    depth = images.new_zeros(V, H, W)
    best = images.new_full((V, H, W), -1.0)
    inv_step = (1 / depth_range[:, 0] - 1 / depth_range[:, 1]) / (num_depth - 1)  # (V,) between planes
    lists = [[int(n) for n in neighbours[v] if int(n) >= 0] for v in range(V)]
    for count in sorted({len(nb) for nb in lists} - {0}):  # views with as many neighbours swept in one batch
        refs = [v for v in range(V) if len(lists[v]) == count]
        idx = torch.tensor([[v, *lists[v]] for v in refs])  # (b, 1 + count)
        planes = depth_hypotheses(depth_range[refs, 0], depth_range[refs, 1], num_depth)  # (b, D) ascending
        vol = sweep(images[idx], K[idx], E[idx], planes)[0] * sweep.temperature  # (b, D, H, W)
        score, arg = vol.max(1)
        best[refs], depth[refs] = score, planes.gather(1, arg.flatten(1)).view_as(arg)
    matched = (best >= zncc_min).to(dtype)
    consistent = torch.zeros(V, H, W, dtype=torch.bool)
    for v in range(V):
        for n in (int(n) for n in neighbours[v] if int(n) >= 0):
            if not bool((depth[n] > 0).any()):
                continue
            _, d_back, err_px, _ = geometric_consistency(depth[v][None], K[v][None], E[v][None], depth[n][None],
                                                         K[n][None], E[n][None])
            d, back = depth[v], d_back[0]
            tol = CONSISTENT_PLANES * torch.maximum(inv_step[v], inv_step[n])
            ok = (err_px[0] < CONSISTENT_PX) & (back > 0) & ((1 / d.clamp_min(1e-12) - 1 / back.clamp_min(1e-12)).abs()
                                                              <= tol)
            consistent[v] |= ok & (d > 0)
    return {"matched": matched.mean((1, 2)), "consistent": consistent.to(dtype).mean((1, 2)),
            "zncc": best.mean((1, 2)), "depth": depth, "best": best}


@dataclass
class PhotoScore:
    """The dense photo-consistency of one SfM model (:func:`model_photo_score`): per registered photo name,
    ``matched`` and ``consistent`` (:func:`photo_consistency`); ``matched_all`` / ``consistent_all`` the means over
    the photos (a photo the model leaves out counts 0 when ``names`` lists it); ``seconds`` the cost."""

    matched: dict[str, float]
    consistent: dict[str, float]
    matched_all: float
    consistent_all: float
    seconds: float = 0.0
    neighbours: dict[str, list[str]] = field(default_factory=dict)


def _photo_pixels(path: Path, size: tuple[int, int]) -> torch.Tensor:
    """The photo at ``path`` as (3, h, w) in [0, 1], area-averaged to ``size`` (w, h)."""
    from PIL import Image

    with Image.open(path) as im:
        x = torch.from_numpy(np.asarray(im.convert("RGB"), dtype=np.float32) / 255.0).permute(2, 0, 1)
    return F.interpolate(x[None], size=(size[1], size[0]), mode="area")[0]


def _undistort(image: torch.Tensor, camera, K_low: np.ndarray, scale: tuple[float, float]) -> torch.Tensor:
    """The low-resolution (3, h, w) ``image`` of a COLMAP ``camera`` resampled onto the pinhole camera ``K_low``
    (3, 3; integer pixel centres at the low resolution, ``scale`` = low / full size along x, y)."""
    from kornia.geometry.transform import remap

    _, h, w = image.shape
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    rays = np.stack([(u - K_low[0, 2]) / K_low[0, 0], (v - K_low[1, 2]) / K_low[1, 1], np.ones_like(u)], -1)
    uv = np.asarray(camera.img_from_cam(rays.reshape(-1, 3), check_cheirality=False))  # full size, COLMAP's pixels
    x = (uv[:, 0] - 0.5 + 0.5) * scale[0] - 0.5  # COLMAP's (0.5-centred) pixel → integer centres, then resized
    y = (uv[:, 1] - 0.5 + 0.5) * scale[1] - 0.5
    mx = torch.from_numpy(x.reshape(1, h, w)).float()
    my = torch.from_numpy(y.reshape(1, h, w)).float()
    return remap(image[None], mx, my, mode="bilinear", padding_mode="border", align_corners=True)[0]


def low_res_photo(camera, path: str | os.PathLike, long_side: int = LONG_SIDE) -> tuple[torch.Tensor, torch.Tensor]:
    """The photo at ``path`` seen by the pycolmap ``camera``, area-averaged to a longer side of ``long_side`` px and
    undistorted to its pinhole camera: ((3, h, w) in [0, 1], (3, 3) float64 intrinsics at that size, integer
    pixel centres)."""
    s = long_side / max(camera.width, camera.height)
    w, h = max(1, round(camera.width * s)), max(1, round(camera.height * s))
    sx, sy = w / camera.width, h / camera.height
    K_full = torch.tensor([[camera.focal_length_x, 0.0, camera.principal_point_x - 0.5],
                           [0.0, camera.focal_length_y, camera.principal_point_y - 0.5], [0.0, 0.0, 1.0]],
                          dtype=torch.float64)  # COLMAP's pixel centres at 0.5 → integers
    K_low = intrinsics_scale(K_full, sx, sy)
    return _undistort(_photo_pixels(Path(path), (w, h)), camera, K_low.numpy(), (sx, sy)), K_low


def model_views(rec, image_dir: str | os.PathLike, long_side: int = LONG_SIDE,
                num_neighbours: int = NUM_NEIGHBOURS) -> tuple[list[str], torch.Tensor, torch.Tensor, torch.Tensor,
                                                               torch.Tensor, torch.Tensor]:
    """The inputs of :func:`photo_consistency` for the pycolmap model ``rec`` and its photos in ``image_dir``:
    (names, images (V, 3, h, w), K (V, 3, 3), E (V, 4, 4), depth_range (V, 2), neighbours (V, k)) over its
    registered photos in name order: each photo at ``long_side`` px, undistorted; its ``num_neighbours``
    photos with the most shared 3D points (at least :data:`MIN_SHARED_POINTS`); planes spanning its points'
    depths (percentiles :data:`DEPTH_PERCENTILES`, widened by :data:`DEPTH_MARGIN`; no neighbour where it has
    fewer than two points in front)."""
    ims = sorted((im for im in rec.images.values() if im.has_pose), key=lambda im: im.name)
    index = {im.image_id: i for i, im in enumerate(ims)}
    point_sets: list[set[int]] = [set() for _ in ims]
    depths: list[list[float]] = [[] for _ in ims]
    poses = [im.cam_from_world().matrix() for im in ims]  # (3, 4) each
    for pid, p in rec.points3D.items():
        for i in {index[el.image_id] for el in p.track.elements if el.image_id in index}:
            point_sets[i].add(pid)
            depths[i].append(float(poses[i][2, :3] @ p.xyz + poses[i][2, 3]))
    V = len(ims)
    k = max(1, num_neighbours)
    nb = torch.full((V, k), -1, dtype=torch.long)
    for i in range(V):
        shared = sorted(((len(point_sets[i] & point_sets[j]), j) for j in range(V) if j != i), reverse=True)
        picks = [j for c, j in shared[:k] if c >= MIN_SHARED_POINTS]
        nb[i, : len(picks)] = torch.tensor(picks, dtype=torch.long)
    rng = torch.zeros(V, 2, dtype=torch.float64)
    for i in range(V):
        z = np.asarray([d for d in depths[i] if d > 0])
        if len(z) < 2:
            nb[i] = -1
            rng[i] = torch.tensor([1.0, 2.0])
            continue
        lo, hi = np.percentile(z, DEPTH_PERCENTILES)
        rng[i] = torch.tensor([lo / DEPTH_MARGIN, max(hi * DEPTH_MARGIN, lo / DEPTH_MARGIN * 1.01)])
    images, Ks = [], []
    for im in ims:
        image, K_low = low_res_photo(im.camera, Path(image_dir) / im.name, long_side)
        images.append(image)
        Ks.append(K_low)
    E = torch.from_numpy(np.stack([np.r_[P, [[0.0, 0.0, 0.0, 1.0]]] for P in poses])) if ims else torch.zeros(0, 4, 4)
    sizes = {tuple(x.shape) for x in images}
    if len(sizes) > 1:  # photos of several sizes: pad to the largest (padding matches nothing)
        Hm, Wm = max(s[1] for s in sizes), max(s[2] for s in sizes)
        images = [F.pad(x, (0, Wm - x.shape[2], 0, Hm - x.shape[1])) for x in images]
    return ([im.name for im in ims], torch.stack(images), torch.stack(Ks).float(), E.float(), rng.float(), nb)


def model_photo_score(rec, image_dir: str | os.PathLike, names: list[str] | None = None,
                      long_side: int = LONG_SIDE, num_neighbours: int = NUM_NEIGHBOURS,
                      num_depth: int = NUM_DEPTH, zncc_min: float = ZNCC_MIN) -> PhotoScore:
    """:func:`photo_consistency` of the pycolmap model ``rec`` on its photos in ``image_dir``
    (:func:`model_views`). With ``names``, the means count a listed photo the model leaves out as 0."""
    import time

    t0 = time.perf_counter()
    reg, images, K, E, rng, nb = model_views(rec, image_dir, long_side, num_neighbours)
    out = photo_consistency(images, K, E, rng, nb, num_depth=num_depth, zncc_min=zncc_min)
    matched = {n: float(out["matched"][i]) for i, n in enumerate(reg)}
    consistent = {n: float(out["consistent"][i]) for i, n in enumerate(reg)}
    listed = names if names is not None else reg
    mean = lambda d: sum(d.get(n, 0.0) for n in listed) / max(len(listed), 1)  # noqa: E731
    neighbours = {n: [reg[int(j)] for j in nb[i] if int(j) >= 0] for i, n in enumerate(reg)}
    return PhotoScore(matched, consistent, mean(matched), mean(consistent), time.perf_counter() - t0, neighbours)
