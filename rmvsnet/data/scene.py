"""Scenes: views with image, camera, depth range and ordered source views, read from the plain
scene layout, the DTU training layout (MVSNet preprocessing) or the BlendedMVS layout.

Plain layout (what ``rmvsnet synth`` and ``rmvsnet colmap`` write)::

    SCENE/images/{v:08d}.png|jpg   SCENE/cams/{v:08d}_cam.txt   SCENE/pair.txt
    SCENE/depths/{v:08d}.pfm       (optional ground truth; 0 = no surface)
    SCENE/masks/{v:08d}.png        (optional)

Image suffixes (.png, .jpg, .jpeg, .tif, .tiff, .bmp) and the .pfm / .png of depths and masks are matched
without regard to case (``00000000.PNG`` is found).

Convention: ``Scene.load_view`` returns intrinsics at the resolution of the returned image; images
are cropped at the bottom/right to a multiple of ``multiple`` (4 for the network), which leaves K
unchanged, after an optional resize by ``scale`` (K scaled with the integer pixel-centre rule).
"""

from __future__ import annotations

import os
import warnings
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from PIL import Image

from rmvsnet.data.io import (
    CamFile,
    image_size,
    read_cam,
    read_image,
    read_pair,
    read_pfm,
    read_pfm_shape,
    validate_cam,
)
from rmvsnet.errors import InputError
from rmvsnet.geometry import intrinsics_scale

__all__ = ["View", "Scene", "LoadedView", "IMAGE_SUFFIXES", "MAX_CAMERA_MAGNITUDE", "MAX_FIELD_OF_VIEW_DEG",
           "MIN_DEPTH", "MIN_DISPARITY_PX", "check_camera_values"]

#: image suffixes a scene may use, matched without regard to case (``.PNG``, ``.Jpg`` ...)
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".tif", ".tiff", ".bmp")
#: largest magnitude of a camera number (extrinsic, intrinsic, depth range): the network computes in float32
#: (max 3.4e38), where 1e39 is inf and the products and squares of numbers beyond ~1e15 overflow
MAX_CAMERA_MAGNITUDE = 1e12
#: smallest DEPTH_MIN: inverse-depth hypotheses and plane homographies divide by it
MIN_DEPTH = 1e-12
#: widest field of view (across the image width or height) a pinhole K may give: fx = 1e-30 px would be 180°
MAX_FIELD_OF_VIEW_DEG = 179.0
#: the depth range must move some pixel of a view by at least this much (image pixels) in one of its source
#: views; below it every depth hypothesis sees the same thing and the "depth" is a constant guess
MIN_DISPARITY_PX = 1.0
_PARALLAX_SAMPLES = 8  # depths along each tested ray (part of the range may lie behind a source)


@dataclass
class View:
    """One view of a scene: files, camera and the best source views (best first)."""

    id: int
    image_path: Path
    cam_path: Path
    cam: CamFile
    sources: list[tuple[int, float]] = field(default_factory=list)
    depth_path: Path | None = None
    mask_path: Path | None = None
    intrinsic_scale: float = 1.0  # factor from the cam file's K to the image's resolution


@dataclass
class LoadedView:
    """A view's arrays, ready for the network: image (H, W, 3) float32 in [0, 1], K (3, 3) and
    E (4, 4) float64, depth range, and GT depth (H, W) (None when the scene has none)."""

    id: int
    image: np.ndarray
    K: np.ndarray
    E: np.ndarray
    depth_min: float
    depth_max: float
    depth: np.ndarray | None = None


def _ids_text(ids: list[int], limit: int = 10) -> str:
    return " ".join(map(str, ids[:limit])) + (f" ... ({len(ids)} in all)" if len(ids) > limit else "")


def _folder_index(folder: Path) -> dict[str, Path]:
    """Lower-case file name -> path of the files in ``folder`` (empty when it does not exist), so that
    ``00000000.PNG`` or ``.Jpg`` is found like ``.png`` on case-sensitive file systems too."""
    try:
        return {e.name.lower(): Path(e.path) for e in os.scandir(folder) if not e.name.startswith(".")}
    except OSError:
        return {}


def _find_image(index: dict[str, Path], stem: str) -> Path | None:
    for suf in IMAGE_SUFFIXES:
        p = index.get(f"{stem}{suf}")
        if p is not None:
            return p
    return None


class Scene:
    """A set of calibrated views. Build with :meth:`from_folder` (auto-detects the layout),
    :meth:`plain`, :meth:`dtu_train` or :meth:`blendedmvs`."""

    def __init__(self, root: str | os.PathLike, views: dict[int, View], name: str | None = None,
                 pair_path: str | os.PathLike | None = None):
        self.root = Path(root)
        self.views = views
        self.name = name or self.root.name
        self.pair_path = Path(pair_path) if pair_path is not None else self.root / "pair.txt"

    def __repr__(self) -> str:
        return f"Scene({str(self.root)!r}, {len(self.views)} views)"

    def __len__(self) -> int:
        return len(self.views)

    @property
    def ids(self) -> list[int]:
        return sorted(self.views)

    # ------------------------------------------------------------------ constructors
    @classmethod
    def from_folder(cls, root: str | os.PathLike, **kw) -> Scene:
        """Detect the layout of ``root`` and read it."""
        root = Path(root)
        if root.exists() and not root.is_dir():
            raise InputError("is a file; expected a scene folder with images/, cams/ and pair.txt", root)
        if not root.is_dir():
            raise InputError("scene folder not found; expected a folder with images/, cams/ and pair.txt", root)
        if (root / "blended_images").is_dir():
            return cls.blendedmvs(root, **kw)
        if (root / "Rectified").is_dir() and (root / "Cameras").is_dir():
            raise InputError("this is a DTU training tree; use Scene.dtu_train(root, scan=...) to pick a scan", root)
        return cls.plain(root, **kw)

    @classmethod
    def plain(cls, root: str | os.PathLike, validate: bool = True) -> Scene:
        root = Path(root)
        pair_path = root / "pair.txt"
        pairs = read_pair(pair_path)
        views = {}
        images, depths, masks = (_folder_index(root / d) for d in ("images", "depths", "masks"))
        for vid, srcs in pairs.items():
            stem = f"{vid:08d}"
            img = _find_image(images, stem)
            if img is None:
                raise InputError(f"pair.txt names view {vid} but there is no image; expected "
                                 f"images/{stem}.png or .jpg (or .jpeg/.tif/.tiff/.bmp, any case)",
                                 root / "images" / f"{stem}.png")
            cam_path = root / "cams" / f"{stem}_cam.txt"
            views[vid] = View(vid, img, cam_path, read_cam(cam_path), srcs, depths.get(f"{stem}.pfm"),
                              masks.get(f"{stem}.png"))
        scene = cls(root, views, pair_path=pair_path)
        if validate:
            scene.validate(pair_path)
        return scene

    @classmethod
    def dtu_train(cls, root: str | os.PathLike, scan: int | str, light: int = 3, validate: bool = True) -> Scene:
        """DTU training layout (MVSNet preprocessing): cams at 1/4 of the 640×512 images."""
        root = Path(root)
        scan = f"scan{scan}" if not str(scan).startswith("scan") else str(scan)
        pair_path = root / "Cameras" / "pair.txt"
        pairs = read_pair(pair_path)
        views = {}
        for vid, srcs in pairs.items():
            img = root / "Rectified" / f"{scan}_train" / f"rect_{vid + 1:03d}_{light}_r5000.png"
            cam_path = root / "Cameras" / "train" / f"{vid:08d}_cam.txt"
            dp = root / "Depths" / f"{scan}_train" / f"depth_map_{vid:04d}.pfm"
            mp = root / "Depths" / f"{scan}_train" / f"depth_visual_{vid:04d}.png"
            views[vid] = View(vid, img, cam_path, read_cam(cam_path), srcs,
                              dp if dp.exists() else None, mp if mp.exists() else None, intrinsic_scale=4.0)
        scene = cls(root, views, name=f"dtu_{scan}_l{light}", pair_path=pair_path)
        if validate:
            scene.validate(pair_path)
        return scene

    @classmethod
    def blendedmvs(cls, root: str | os.PathLike, validate: bool = True) -> Scene:
        root = Path(root)
        pair_path = root / "cams" / "pair.txt"
        pairs = read_pair(pair_path)
        views = {}
        images = _folder_index(root / "blended_images")
        for vid, srcs in pairs.items():
            img = _find_image(images, f"{vid:08d}") or root / "blended_images" / f"{vid:08d}.jpg"
            cam_path = root / "cams" / f"{vid:08d}_cam.txt"
            dp = root / "rendered_depth_maps" / f"{vid:08d}.pfm"
            views[vid] = View(vid, img, cam_path, read_cam(cam_path), srcs, dp if dp.exists() else None)
        scene = cls(root, views, pair_path=pair_path)
        if validate:
            scene.validate(pair_path)
        return scene

    # ------------------------------------------------------------------ checks
    def validate(self, pair_path: Path | None = None) -> None:
        """Check the whole scene before any compute, so that a bad file late in the list fails at once.

        Checks, in this order: every source id in pair.txt names a view of the scene; every camera
        is valid (:func:`rmvsnet.data.io.validate_cam`) and has a depth range; every image decodes
        completely (a truncated file fails here, not after hours of compute) and its principal point
        lies inside it; the camera values suit float32 and give parallax
        (:func:`check_camera_values`) (views may differ in size: ``depth`` and ``reconstruct`` keep each view's own;
        :meth:`check_one_size` is the check for callers that stack a sample's views, e.g. training);
        ground-truth depth PFMs have a complete header and
        data, one channel and the image's size. Non-finite GT depths are allowed: they mean "no
        ground truth" (as 0 does) wherever GT is read.

        Raises:
            InputError: naming the offending file.
        """
        pair_path = pair_path or self.pair_path
        for vid, v in self.views.items():
            for s, _ in v.sources:
                if s not in self.views:
                    raise InputError(f"view {vid} lists source view {s}, which is not in the scene "
                                     f"(views: {_ids_text(self.ids)})", pair_path)
        for v in self.views.values():
            validate_cam(v.cam, v.cam_path, need_depth=True)
        sizes: dict[int, tuple[int, int]] = {}
        for vid, v in self.views.items():
            W, H = sizes[vid] = image_size(v.image_path, decode=True)
            K = self.image_intrinsic(vid)
            if not (0 < K[0, 2] < W and 0 < K[1, 2] < H):
                raise InputError(
                    f"principal point ({K[0, 2]:.1f}, {K[1, 2]:.1f}) lies outside the {W}x{H} image "
                    f"{v.image_path.name}; the camera does not match the image size", v.cam_path)
        check_camera_values(self, sizes)
        for vid, v in self.views.items():
            if v.depth_path is not None:
                W, H = sizes[vid]
                h, w, c = read_pfm_shape(v.depth_path)
                if c != 1:
                    raise InputError("ground-truth depth is a 3-channel PFM (PF); expected 1 channel (Pf)",
                                     v.depth_path)
                if (w, h) != (W, H) and v.intrinsic_scale == 1.0:
                    raise InputError(f"depth map is {w}x{h} but the image {v.image_path.name} is {W}x{H}; expected "
                                     "the same size", v.depth_path)

    def check_one_size(self) -> None:
        """For callers that stack a sample's views into one tensor (training, ``predict``): a view and its
        sources share one image size, the odd one out being named.

        Raises:
            InputError: naming the odd image.
        """

        sizes = {vid: image_size(v.image_path, decode=False) for vid, v in self.views.items()}
        common = Counter(sizes.values())
        for vid, v in self.views.items():
            for s, _ in v.sources:
                if sizes[s] != sizes[vid]:
                    odd = s if common[sizes[s]] <= common[sizes[vid]] else vid
                    other = vid if odd == s else s
                    (w, h), (W, H) = sizes[odd], sizes[other]
                    raise InputError(
                        f"image is {w}x{h} but view {other} ({self.views[other].image_path.name}), which it is paired "
                        f"with, is {W}x{H}; views stacked together must share one image size (resize the image and "
                        "scale its cam's K)", self.views[odd].image_path)

    def image_intrinsic(self, vid: int) -> np.ndarray:
        """View ``vid``'s K (3, 3) at the resolution of its image file: the cam file's, times ``intrinsic_scale``."""
        v = self.views[vid]
        return v.cam.intrinsic * np.array([[v.intrinsic_scale] * 3] * 2 + [[1, 1, 1]])

    def source_ids(self, ref: int, num_views: int) -> list[int]:
        """The ``num_views − 1`` best source views of ``ref`` (pair.txt order)."""
        if ref not in self.views:
            raise InputError(f"reference view {ref} is not in the scene (views: {_ids_text(self.ids)})",
                             self.pair_path)
        srcs = [s for s, _ in self.views[ref].sources if s in self.views][: num_views - 1]
        if not srcs:
            raise InputError(f"reference view {ref} has no usable source view; expected at least one source id "
                             "after its count", self.pair_path)
        return srcs

    # ------------------------------------------------------------------ loading
    def load_view(
        self, vid: int, scale: float = 1.0, multiple: int = 4, with_depth: bool = True, num_depth: int | None = None
    ) -> LoadedView:
        """Load view ``vid`` resized by ``scale`` and cropped to a multiple of ``multiple``.

        ``num_depth`` completes the depth range of cams that give only ``DEPTH_MIN DEPTH_INTERVAL``.
        """

        v = self.views[vid]
        img = read_image(v.image_path)
        H0, W0 = img.shape[:2]
        K = torch.from_numpy(v.cam.intrinsic.copy())
        if v.intrinsic_scale != 1.0:
            K = intrinsics_scale(K, v.intrinsic_scale)
        depth = None
        if with_depth and v.depth_path is not None:
            depth = read_pfm(v.depth_path)
            if depth.ndim != 2:
                raise InputError("ground-truth depth must be a 1-channel PFM (Pf)", v.depth_path)
            depth = np.where(np.isfinite(depth) & (depth > 0), depth, 0).astype(np.float32)
        if scale != 1.0:
            W1, H1 = round(W0 * scale), round(H0 * scale)
            img = np.asarray(Image.fromarray((img * 255).astype(np.uint8)).resize((W1, H1), Image.BILINEAR),
                             dtype=np.float32) / 255.0
            K = intrinsics_scale(K, W1 / W0, H1 / H0)
        if depth is not None and depth.shape != img.shape[:2]:
            # nearest resize keeps depth edges sharp (no mixed surfaces)
            Hd, Wd = depth.shape
            ys = np.clip(((np.arange(img.shape[0]) + 0.5) * Hd / img.shape[0]).astype(int), 0, Hd - 1)
            xs = np.clip(((np.arange(img.shape[1]) + 0.5) * Wd / img.shape[1]).astype(int), 0, Wd - 1)
            depth = depth[ys][:, xs]
        H, W = img.shape[:2]
        Hc, Wc = H - H % multiple, W - W % multiple
        img = np.ascontiguousarray(img[:Hc, :Wc])
        if depth is not None:
            depth = np.ascontiguousarray(depth[:Hc, :Wc])
        try:
            dmin, dmax = v.cam.depth_range(num_depth)
        except InputError as e:
            raise InputError(e.message, v.cam_path) from None
        return LoadedView(vid, img, K.numpy(), v.cam.extrinsic.copy(), float(dmin), float(dmax), depth)


def check_camera_values(scene: Scene, sizes: dict[int, tuple[int, int]]) -> None:
    """Check the values of every camera of ``scene`` at once (vectorised) for what would run in float32 as
    NaN or as a degenerate projection, and come out as a plausible constant depth map with exit code 0.

    Per view: every number of E, K and the depth range within ±:data:`MAX_CAMERA_MAGNITUDE` (a translation of
    1e39 is finite in float64 but inf in float32) and DEPTH_MIN ≥ :data:`MIN_DEPTH`; a field of view below
    :data:`MAX_FIELD_OF_VIEW_DEG` (fx = 1e-30 is no pinhole camera); some source view sees part of the depth
    range in front of it; and parallax: along the rays of the image corners and principal point (the range
    sampled at 8 inverse depths), the part of the range in front of a source moves across at least
    :data:`MIN_DISPARITY_PX` of it in at least one source (identical or absurdly distant cameras see none).
    Views whose d_max comes only from ``--num-depth`` skip the last two checks. The structural checks (finite,
    orthonormal R, fx > 0, d_min < d_max) are :func:`rmvsnet.data.io.validate_cam`'s.

    Args:
        scene: its cams read and validated. sizes: view id -> (W, H) of its image file.

    Raises:
        InputError: naming the first offending view's cam file.
    """
    ids = sorted(scene.views)
    if not ids:
        return
    n = len(ids)
    cams = [scene.views[v].cam for v in ids]
    E = np.stack([c.extrinsic for c in cams])  # (N, 4, 4)
    K = np.stack([scene.image_intrinsic(v) for v in ids])  # (N, 3, 3)
    dmin = np.array([c.depth_min for c in cams], dtype=np.float64)
    dmax = np.array([np.nan if c.depth_max is None else c.depth_max for c in cams], dtype=np.float64)
    WH = np.array([sizes[v] for v in ids], dtype=np.float64)  # (N, 2)

    def where(i) -> Path:
        return scene.views[ids[int(i)]].cam_path

    numbers = np.concatenate([E.reshape(n, 16), np.stack([c.intrinsic for c in cams]).reshape(n, 9),
                              np.stack([dmin, np.nan_to_num(dmax)], 1)], 1)  # (N, 27), as in the files
    too_big = np.abs(numbers) > MAX_CAMERA_MAGNITUDE
    if too_big.any():
        i, j = np.argwhere(too_big)[0]
        what = "extrinsic" if j < 16 else "intrinsic" if j < 25 else "depth range"
        raise InputError(f"{what} value {numbers[i, j]:g} exceeds {MAX_CAMERA_MAGNITUDE:g} in magnitude, beyond what "
                         "float32 (max 3.4e38) computes with; expected a camera in scene units (rescale the scene)",
                         where(i))
    if (dmin < MIN_DEPTH).any():
        i = np.argmax(dmin < MIN_DEPTH)
        raise InputError(f"DEPTH_MIN {dmin[i]:g} is below {MIN_DEPTH:g}, beyond what float32 computes with "
                         "(hypotheses divide by it); expected a depth range in scene units", where(i))
    with np.errstate(divide="ignore", over="ignore"):
        fov = np.degrees(2 * np.arctan(WH / 2 / np.stack([K[:, 0, 0], K[:, 1, 1]], 1)))  # (N, 2)
    if (fov >= MAX_FIELD_OF_VIEW_DEG).any():
        i, j = np.argwhere(fov >= MAX_FIELD_OF_VIEW_DEG)[0]
        raise InputError(f"{'fx' if j == 0 else 'fy'}={K[i, j, j]:g} px gives a {fov[i, j]:.1f}° field of view "
                         f"across the {int(WH[i, j])}-px image {scene.views[ids[i]].image_path.name}; expected a "
                         f"pinhole K in pixels of this image (field of view < {MAX_FIELD_OF_VIEW_DEG:g}°)", where(i))

    # parallax, for every (view, source) pair at once
    index = {v: i for i, v in enumerate(ids)}
    pairs = np.array([(index[v], index[s]) for v in ids for s, _ in scene.views[v].sources if s in index],
                     dtype=np.int64).reshape(-1, 2)
    pairs = pairs[np.isfinite(dmax[pairs[:, 0]])]
    if len(pairs) == 0:
        return
    r, s = pairs[:, 0], pairs[:, 1]
    W, H, cx, cy = WH[r, 0], WH[r, 1], K[r, 0, 2], K[r, 1, 2]
    zero = np.zeros_like(W)
    u = np.stack([zero, W - 1, zero, W - 1, cx], 1)  # (P, 5): the corners and the principal point
    v = np.stack([zero, zero, H - 1, H - 1, cy], 1)
    rays = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(K[r]).transpose(0, 2, 1)  # (P, 5, 3), z = 1
    t = np.linspace(0.0, 1.0, _PARALLAX_SAMPLES)
    depth = 1 / (1 / dmin[r, None] + t * (1 / dmax[r, None] - 1 / dmin[r, None]))  # (P, S), inverse-depth spaced
    rel = E[s] @ np.linalg.inv(E[r])  # (P, 4, 4): reference camera -> source camera
    P, S = len(r), _PARALLAX_SAMPLES
    X = (rays[:, :, None] * depth[:, None, :, None]).reshape(P, 5 * S, 3)
    X = (X @ rel[:, :3, :3].transpose(0, 2, 1) + rel[:, None, :3, 3]).reshape(P, 5, S, 3)  # in the source camera
    x = (X.reshape(P, 5 * S, 3) @ K[s].transpose(0, 2, 1)).reshape(P, 5, S, 3)
    seen = X[..., 2] > 0  # in front of the source
    with np.errstate(divide="ignore", invalid="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # rays seen nowhere: all-NaN, ruled out below
        px = np.where(seen[..., None], x[..., :2] / x[..., 2:], np.nan)  # (P, 5, S, 2)
        span = np.linalg.norm(np.nanmax(px, 2) - np.nanmin(px, 2), axis=-1)  # (P, 5): collinear: first to last
    span = np.where(seen.sum(2) >= 2, span, -np.inf).max(1)  # (P,)
    best = np.full(n, -np.inf)
    np.maximum.at(best, r, span)
    checked = np.zeros(n, bool)
    checked[r] = True
    srcs = lambda i: ", ".join(str(ids[j]) for j in s[r == i][:5])  # noqa: E731
    behind = checked & (best == -np.inf)
    if behind.any():
        i = int(np.argmax(behind))
        raise InputError(f"view {ids[i]}'s depth range {dmin[i]:g}..{dmax[i]:g} lies behind every one of its source "
                         f"cameras ({srcs(i)}); expected source views that see it (check the extrinsics: "
                         "world->camera)", where(i))
    flat = checked & (best < MIN_DISPARITY_PX)
    if flat.any():
        i = int(np.argmax(flat))
        raise InputError(
            f"view {ids[i]}'s depth range {dmin[i]:g}..{dmax[i]:g} moves its pixels by at most {best[i]:.2g} px in its "
            f"source views ({srcs(i)}): no parallax, so depth cannot be told apart; expected cameras that see the "
            f"depth range shift by >= {MIN_DISPARITY_PX:g} px (not identical, not absurdly far apart)", where(i))
