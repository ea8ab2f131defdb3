"""rmvsnet depth maps → a COLMAP dense workspace, so that COLMAP's fusion and meshing can take over
(``pycolmap.stereo_fusion`` runs on the CPU). K is written in the convention of COLMAP's dense code
(:mod:`rmvsnet.data.colmap`)."""

from __future__ import annotations

import contextlib
import json
import math
import os
import shutil
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from PIL import Image

from rmvsnet.data.colmap import write_colmap_array
from rmvsnet.data.io import read_cam, read_image, read_pfm, write_image, write_text
from rmvsnet.data.scene import Scene
from rmvsnet.errors import InputError
from rmvsnet.geometry import intrinsics_scale

__all__ = ["ExportReport", "export_colmap_dense"]

TRACK_DEPTH_TOLERANCE = 0.01  # export: relative depth agreement for a depth sample to join a track
NORMAL_EDGE_RATIO = 3.0  # export normals: neighbouring depth steps this uneven mark an edge
NETWORK_MULTIPLE = 4  # images are cropped to a multiple of this before the network (Scene.load_view)


@dataclass
class ExportReport:
    """What :func:`export_colmap_dense` wrote."""

    out_dir: Path
    names: list[str]
    depth_files: list[Path]
    size: dict[str, tuple[int, int]]
    num_points: int
    missing: list[int] = field(default_factory=list)

    def summary(self) -> str:
        s = (f"COLMAP dense workspace with {len(self.names)} depth maps in {self.out_dir} "
             f"({self.num_points} sparse points for view overlap)")
        if self.missing:
            s += f"\nno depth map for view(s) {self.missing[:20]}: left out"
        return s + (f"\nnext: `colmap stereo_fusion --workspace_path {self.out_dir} --output_path fused.ply` or, "
                    f"in Python, pycolmap.stereo_fusion('fused.ply', '{self.out_dir}', output_type='PLY')")


def _depth_grid(W: int, H: int, Wd: int, Hd: int) -> tuple[float, float]:
    """Scale factors from a (H, W) image to a (Hd, Wd) depth map computed from it.

    A map ``n`` times smaller (integer n) is taken as the network's output on the top-left crop to a
    multiple of 4 (Scene.load_view), i.e. exactly 1/n; any other size as a resize of the whole image.
    """
    n = round(W / Wd)
    if n >= 1 and 0 <= W - n * Wd < NETWORK_MULTIPLE * n and 0 <= H - n * Hd < NETWORK_MULTIPLE * n:
        return 1.0 / n, 1.0 / n
    return Wd / W, Hd / H


def _scaled_K(K: np.ndarray, sx: float, sy: float) -> np.ndarray:
    return intrinsics_scale(torch.from_numpy(np.asarray(K, dtype=np.float64)), sx, sy).numpy()


def _pfm_size(path: Path) -> tuple[int, int] | None:
    """(W, H) from a PFM header, None when unreadable."""
    try:
        with open(path, "rb") as f:
            f.readline()
            w, h = (int(x) for x in f.readline().split())
        return w, h
    except (OSError, ValueError):
        return None


def _normals_from_depth(depth: np.ndarray, K: np.ndarray) -> np.ndarray:
    """(H, W, 3) camera-frame unit normals facing the camera; 0 where the depth is 0.

    Tangents are central differences where both neighbours are valid and neither step is more than
    ``NORMAL_EDGE_RATIO`` times the other in depth; otherwise the valid one-sided difference closer
    in depth (normals do not bridge depth edges). With no valid neighbour the normal faces the ray.
    """
    H, W = depth.shape
    u, v = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))
    rays = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1)
    P = rays * depth[..., None]
    valid = depth > 0

    def tangent(axis: int) -> tuple[np.ndarray, np.ndarray]:
        lo = (slice(None), slice(0, -1)) if axis == 1 else (slice(0, -1), slice(None))
        hi = (slice(None), slice(1, None)) if axis == 1 else (slice(1, None), slice(None))
        fwd, bwd = np.zeros_like(P), np.zeros_like(P)
        okf, okb = np.zeros_like(valid), np.zeros_like(valid)
        fwd[lo] = bwd[hi] = P[hi] - P[lo]
        okf[lo] = okb[hi] = valid[lo] & valid[hi]
        zf, zb = np.abs(fwd[..., 2]), np.abs(bwd[..., 2])
        smooth = okf & okb & (np.maximum(zf, zb) <= NORMAL_EDGE_RATIO * np.minimum(zf, zb) + 1e-12)
        use_f = okf & (~okb | (zf <= zb))
        t = np.where(use_f[..., None], fwd, bwd)
        return np.where(smooth[..., None], (fwd + bwd) / 2, t), okf | okb

    tx, okx = tangent(1)
    ty, oky = tangent(0)
    n = np.where((valid & okx & oky)[..., None], np.cross(tx, ty), -rays)
    n = np.where((n * rays).sum(-1, keepdims=True) > 0, -n, n)  # face the camera
    n = n / np.maximum(np.linalg.norm(n, axis=-1, keepdims=True), 1e-12)
    return np.where(valid[..., None], n, 0).astype(np.float32)


def _resize_nearest(a: np.ndarray, H: int, W: int) -> np.ndarray:
    ys = np.clip(((np.arange(H) + 0.5) * a.shape[0] / H).astype(int), 0, a.shape[0] - 1)
    xs = np.clip(((np.arange(W) + 0.5) * a.shape[1] / W).astype(int), 0, a.shape[1] - 1)
    return a[ys][:, xs]


def _image_on_grid(path: Path, K_img: np.ndarray, K_d: np.ndarray, Wd: int, Hd: int) -> np.ndarray:
    """The image resampled (area average) onto the depth map's pixel grid, from the two intrinsics."""
    img = Image.fromarray((read_image(path) * 255 + 0.5).astype(np.uint8))  # any mode, 16-bit included
    ax, ay = K_img[0, 0] / K_d[0, 0], K_img[1, 1] / K_d[1, 1]  # image pixels per depth pixel
    # depth-pixel edges -0.5 and Wd - 0.5 in image coordinates (centres at integers), then PIL's edge coordinates
    x0, y0 = (-0.5 - K_d[0, 2]) * ax + K_img[0, 2] + 0.5, (-0.5 - K_d[1, 2]) * ay + K_img[1, 2] + 0.5
    box = (x0, y0, x0 + Wd * ax, y0 + Hd * ay)
    if np.allclose(box, (0, 0, *img.size), atol=1e-6) and img.size == (Wd, Hd):
        return np.asarray(img)
    W, H = img.size
    pad = max(0, math.ceil(max(-box[0], -box[1], box[2] - W, box[3] - H)))
    if pad:  # the grid reaches past the image border (rounding in a resize): repeat the edge pixels
        img = Image.fromarray(np.pad(np.asarray(img), ((pad, pad), (pad, pad), (0, 0)), mode="edge"))
        box = tuple(b + pad for b in box)
    return np.asarray(img.resize((Wd, Hd), Image.BOX, box=box))


def _find_depth(depths_dir: Path, v: int, kinds: Sequence[str]) -> Path | None:
    for k in kinds:
        p = depths_dir / f"{v:08d}_{k}.pfm"
        if p.exists():
            return p
    return None


@dataclass
class _ExportView:
    view: int
    name: str
    image_id: int
    depth: np.ndarray  # (Hd, Wd), 0 = none
    K: np.ndarray  # at the depth resolution, rmvsnet convention
    E: np.ndarray
    image: np.ndarray  # (Hd, Wd, 3) uint8


def _depth_intrinsics(scene: Scene, v: int, depth_path: Path, depth: np.ndarray, run_cams: Path | None):
    """K at the depth map's resolution: from the depth run's ``cams/`` (K at the ``_init`` resolution,
    exact also after ``--scale``) when present, else from the scene camera and the size ratio."""
    view = scene.views[v]
    Hd, Wd = depth.shape
    K_img = view.cam.intrinsic * np.array([[view.intrinsic_scale] * 3] * 2 + [[1, 1, 1]])
    cam_path = None if run_cams is None else run_cams / f"{v:08d}_cam.txt"
    if cam_path is not None and cam_path.exists():
        K = read_cam(cam_path).intrinsic
        init = _pfm_size(depth_path.with_name(f"{v:08d}_init.pfm")) or (Wd, Hd)
        K = _scaled_K(K, Wd / init[0], Hd / init[1])
    else:
        with Image.open(view.image_path) as pil:
            W, H = pil.size
        K = _scaled_K(K_img, *_depth_grid(W, H, Wd, Hd))
    if not (0 < K[0, 2] < Wd and 0 < K[1, 2] < Hd):
        raise InputError(f"depth map is {Wd}x{Hd}, but its camera's principal point ({K[0, 2]:.1f}, {K[1, 2]:.1f}) "
                         "lies outside it; the depth maps do not belong to this scene", depth_path)
    return K, K_img


def _overlap_points(views: list[_ExportView], per_view: int, rng: np.random.Generator):
    """Depth samples with the views whose depth maps agree (COLMAP's fusion ranks views by shared points).

    Returns:
        world points (P, 3) and per view the observations [(xy (2,), point index)].
    """
    world, obs = [], [[] for _ in views]
    for k, a in enumerate(views):
        vv, uu = np.nonzero(a.depth > 0)
        if len(vv) == 0:
            continue
        pick = rng.choice(len(vv), size=min(per_view, len(vv)), replace=False)
        vv, uu = vv[pick], uu[pick]
        d = a.depth[vv, uu].astype(np.float64)
        cam = np.stack([(uu - a.K[0, 2]) / a.K[0, 0] * d, (vv - a.K[1, 2]) / a.K[1, 1] * d, d], -1)
        X = (cam - a.E[:3, 3]) @ a.E[:3, :3]  # Rᵀ (x − t)
        seen = np.full((len(X), len(views)), False)
        xy = np.zeros((len(X), len(views), 2))
        seen[:, k], xy[:, k] = True, np.stack([uu, vv], -1)
        for k2, b in enumerate(views):
            if k2 == k:
                continue
            c = X @ b.E[:3, :3].T + b.E[:3, 3]
            z = c[:, 2]
            with np.errstate(divide="ignore", invalid="ignore"):
                uv = np.stack([b.K[0, 0] * c[:, 0] / z + b.K[0, 2], b.K[1, 1] * c[:, 1] / z + b.K[1, 2]], -1)
            iu, iv = np.round(uv[:, 0]), np.round(uv[:, 1])
            inside = (z > 0) & (iu >= 0) & (iv >= 0) & (iu < b.depth.shape[1]) & (iv < b.depth.shape[0])
            dz = np.zeros_like(z)
            dz[inside] = b.depth[iv[inside].astype(int), iu[inside].astype(int)]
            seen[:, k2] = inside & (dz > 0) & (np.abs(dz - z) < TRACK_DEPTH_TOLERANCE * dz)
            xy[:, k2] = uv
        for p in np.nonzero(seen.sum(1) >= 2)[0]:
            for j in np.nonzero(seen[p])[0]:
                obs[j].append((xy[p, j], len(world)))
            world.append(X[p])
    return np.asarray(world).reshape(-1, 3), obs


def export_colmap_dense(
    scene_dir: str | os.PathLike,
    depths_dir: str | os.PathLike,
    out_dir: str | os.PathLike,
    depth_kinds: Sequence[str] = ("refined", "init"),
    min_probability: float | None = None,
    input_types: Sequence[str] = ("geometric",),
    points_per_view: int = 2000,
) -> ExportReport:
    """Write rmvsnet depth maps as a COLMAP dense workspace.

    Layout written (``OUT`` = ``out_dir``)::

        OUT/images/{name}                              the image at the depth map's resolution
        OUT/sparse/{cameras,images,points3D,...}.bin   one PINHOLE camera per view, poses, points
        OUT/stereo/depth_maps/{name}.geometric.bin     depth (0 = none), COLMAP array format
        OUT/stereo/normal_maps/{name}.geometric.bin    camera-frame normals (from the depth map)
        OUT/stereo/patch-match.cfg, fusion.cfg         image names (sources from pair.txt)

    Images and cameras are brought to the depth maps' resolution (COLMAP's fusion rescales K
    without the half-pixel term, so equal sizes keep it exact); K is written in the convention of
    COLMAP's dense code (module docstring). K at the depth resolution comes from the depth run's
    ``cams/`` beside ``depths/`` when present (exact after ``rmvsnet depth --scale``), else from the
    scene camera: a map n times smaller is the network's output on the crop to a multiple of 4.
    The sparse points are depth samples (``points_per_view`` per view) with tracks of the views
    whose depth maps agree within 1 %: COLMAP's fusion picks the views to compare by shared sparse
    points. Names and COLMAP image ids come from ``views.json`` when the scene has one (a scene
    from :func:`colmap_to_scene`), else from the scene's image files.

    Args:
        scene_dir: the scene the depth maps were computed for.
        depths_dir: folder with ``{v:08d}_{kind}.pfm`` (or its parent, holding ``depths/``).
        depth_kinds: which depth map to take per view, first found wins.
        min_probability: when given, zero the pixels whose ``{v:08d}_prob.pfm`` is below it.
        input_types: COLMAP map types to write (``geometric`` and/or ``photometric``).
        points_per_view: depth samples per view for the sparse model.
    """
    import pycolmap

    scene_dir = Path(scene_dir)
    scene = Scene.from_folder(scene_dir)
    depths_dir, out_dir = Path(depths_dir), Path(out_dir)
    if not depths_dir.is_dir():
        raise InputError("depth folder not found; expected rmvsnet outputs {v:08d}_refined.pfm / _init.pfm",
                         depths_dir)
    if not any(depths_dir.glob("*.pfm")) and (depths_dir / "depths").is_dir():
        depths_dir = depths_dir / "depths"
    run_cams = depths_dir.parent / "cams"  # rmvsnet depth writes OUT/depths and OUT/cams (K at depth resolution)
    if not run_cams.is_dir() or run_cams.resolve() == (scene_dir / "cams").resolve():
        run_cams = None
    for t in input_types:
        if t not in ("geometric", "photometric"):
            raise InputError(f"unknown COLMAP input type {t!r}; expected geometric or photometric")
    names_json = scene_dir / "views.json"
    meta = {}
    if names_json.exists():
        try:
            meta = {int(k): v for k, v in json.loads(names_json.read_text()).items()}
        except (ValueError, AttributeError) as e:
            raise InputError(f"unreadable views.json ({e.__class__.__name__}); expected "
                             '{"0": {"name": ..., "colmap_image_id": ...}, ...}', names_json) from None

    views: list[_ExportView] = []
    missing = []
    for v in scene.ids:
        path = _find_depth(depths_dir, v, depth_kinds)
        if path is None:
            missing.append(v)
            continue
        depth = read_pfm(path)
        if depth.ndim != 2:
            raise InputError("depth map must be a 1-channel PFM (Pf)", path)
        depth = np.where(np.isfinite(depth) & (depth > 0), depth, 0).astype(np.float32)
        if min_probability is not None:
            prob = read_pfm(depths_dir / f"{v:08d}_prob.pfm")
            if prob.shape != depth.shape:
                prob = _resize_nearest(prob, *depth.shape)
            depth = np.where(prob >= min_probability, depth, 0).astype(np.float32)
        K, K_img = _depth_intrinsics(scene, v, path, depth, run_cams)
        info = meta.get(v, {})
        views.append(_ExportView(v, info.get("name") or scene.views[v].image_path.name,
                                 int(info.get("colmap_image_id", v + 1)), depth, K, scene.views[v].cam.extrinsic,
                                 _image_on_grid(scene.views[v].image_path, K_img, K, depth.shape[1], depth.shape[0])))
    if not views:
        raise InputError(f"no depth maps {{v:08d}}_{{{'|'.join(depth_kinds)}}}.pfm for the scene's views",
                         depths_dir)
    if len({x.image_id for x in views}) != len(views):  # a hand-edited views.json: fresh ids
        for i, x in enumerate(views):
            x.image_id = i + 1

    for x in views:
        write_image(out_dir / "images" / x.name, x.image)
        normals = _normals_from_depth(x.depth, x.K)
        for t in input_types:
            write_colmap_array(out_dir / "stereo" / "depth_maps" / f"{x.name}.{t}.bin", x.depth)
            write_colmap_array(out_dir / "stereo" / "normal_maps" / f"{x.name}.{t}.bin", normals)

    world, obs = _overlap_points(views, points_per_view, np.random.default_rng(0))
    rec = pycolmap.Reconstruction()
    tracks: dict[int, list] = {}
    for k, x in enumerate(views):
        Hd, Wd = x.depth.shape
        rec.add_camera_with_trivial_rig(pycolmap.Camera(camera_id=k + 1, model="PINHOLE", width=Wd, height=Hd,
                                                        params=[x.K[0, 0], x.K[1, 1], x.K[0, 2], x.K[1, 2]]))
        kp = np.array([o[0] for o in obs[k]], dtype=np.float64).reshape(-1, 2)
        rec.add_image_with_trivial_frame(pycolmap.Image(name=x.name, keypoints=kp, camera_id=k + 1,
                                                        image_id=x.image_id),
                                         pycolmap.Rigid3d(pycolmap.Rotation3d(x.E[:3, :3]), x.E[:3, 3]))
        for i2d, (_, pidx) in enumerate(obs[k]):
            tracks.setdefault(pidx, []).append(pycolmap.TrackElement(x.image_id, i2d))
    for pidx, elements in tracks.items():
        rec.add_point3D(world[pidx], pycolmap.Track(elements))
    sparse = out_dir / "sparse"
    sparse.mkdir(parents=True, exist_ok=True)
    with _staging(sparse) as tmp:
        rec.write(str(tmp))

    by_view = {x.view: x.name for x in views}
    pm = []
    for x in views:
        srcs = [by_view[s] for s, _ in scene.views[x.view].sources if s in by_view]
        pm += [x.name, ", ".join(srcs) if srcs else "__auto__, 20"]
    write_text(out_dir / "stereo" / "patch-match.cfg", "\n".join(pm) + "\n")
    write_text(out_dir / "stereo" / "fusion.cfg", "\n".join(x.name for x in views) + "\n")
    return ExportReport(out_dir, [x.name for x in views],
                        [out_dir / "stereo" / "depth_maps" / f"{x.name}.{input_types[0]}.bin" for x in views],
                        {x.name: x.depth.shape[::-1] for x in views}, len(world), missing)


@contextlib.contextmanager
def _staging(folder: Path) -> Iterator[Path]:
    """A temporary sibling folder whose files are moved into ``folder`` on success (atomic per file)."""
    tmp = folder.parent / f".{folder.name}.tmp"
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir(parents=True)
    try:
        yield tmp
        for f in tmp.iterdir():
            os.replace(f, folder / f.name)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
