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

__all__ = ["View", "Scene", "LoadedView", "IMAGE_SUFFIXES"]

#: image suffixes a scene may use, matched without regard to case (``.PNG``, ``.Jpg`` ...)
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".tif", ".tiff", ".bmp")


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
        lies inside it (views may differ in size: ``depth`` and ``reconstruct`` keep each view's own;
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
            K = v.cam.intrinsic * np.array([[v.intrinsic_scale] * 3] * 2 + [[1, 1, 1]])
            if not (0 < K[0, 2] < W and 0 < K[1, 2] < H):
                raise InputError(
                    f"principal point ({K[0, 2]:.1f}, {K[1, 2]:.1f}) lies outside the {W}x{H} image "
                    f"{v.image_path.name}; the camera does not match the image size", v.cam_path)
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
