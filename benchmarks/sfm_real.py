"""Real photos, no cameras → ``run_sfm`` → ``reconstruct`` (shipped GRU, defaults), checked against the cameras
and object masks the data set gives (no ground-truth cloud): DTU scan 65 (12 photos,
640×480, DTU's cameras and object masks; by default the development copy beside the repository, test data that is
not distributed).

Cameras: the SfM cameras after the similarity that maps their centres onto the given ones (rotation error
gauge-free, as in ``sfm_cameras.py``). Cloud: mapped into the given frame by the same similarity, then
projected into every given camera. Silhouette agreement: the fraction of fused points that fall inside the
object mask in every view whose image they project into (a point on the object lies inside its silhouette
in every view, occluded or not). Mask coverage: per view, the fraction of the mask's 4×4-pixel cells that
some fused point projects into. Prints a markdown table; the fused cloud's picture is ``OUT/fused.png``.

    python benchmarks/sfm_real.py --scene DTU_SCAN65 --scale 0.5 --given-cameras
"""

from __future__ import annotations

import argparse
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
from PIL import Image

sys.path.insert(0, str(Path(__file__).resolve().parent))
from sfm_cameras import camera_errors, similarity_to_given  # noqa: E402

from rmvsnet.data.io import read_cam  # noqa: E402
from rmvsnet.data.scene import Scene  # noqa: E402
from rmvsnet.pipeline.pointcloud import read_ply  # noqa: E402
from rmvsnet.pipeline.reconstruct import ReconstructOptions, reconstruct  # noqa: E402
from rmvsnet.pipeline.sfm import run_sfm  # noqa: E402
from rmvsnet.weights import load_pretrained  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
CELL = 4  # mask coverage: cells of CELL x CELL pixels


def mask_scores(pts: np.ndarray, given: Path, stems: list[str]) -> tuple[float, list[float]]:
    """(fraction of points inside the mask in every view they project into, per-view mask cell coverage)."""
    inside_all = np.ones(len(pts), bool)
    coverage = []
    X = np.c_[pts, np.ones(len(pts))]
    for s in stems:
        cam = read_cam(given / "cams" / f"{s}_cam.txt")
        mask = np.asarray(Image.open(given / "masks" / f"{s}.png").convert("L")) > 127
        H, W = mask.shape
        x = (cam.extrinsic @ X.T)[:3]
        uvw = cam.intrinsic @ x
        u, v = uvw[0] / uvw[2], uvw[1] / uvw[2]
        iu, iv = np.round(u).astype(int), np.round(v).astype(int)
        seen = (x[2] > 0) & (iu >= 0) & (iu < W) & (iv >= 0) & (iv < H)
        hit = np.zeros(len(pts), bool)
        hit[seen] = mask[iv[seen], iu[seen]]
        inside_all &= ~seen | hit
        cells = np.zeros((H // CELL + 1, W // CELL + 1), bool)
        cells[iv[seen] // CELL, iu[seen] // CELL] = True
        mcells = np.zeros_like(cells)
        yy, xx = np.nonzero(mask)
        mcells[yy // CELL, xx // CELL] = True
        coverage.append(float((cells & mcells).sum() / max(mcells.sum(), 1)))
    return float(inside_all.mean()), coverage


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--scene", default=str(REPO.parent / "shared" / "realdata" / "dtu_scan65_12v"),
                   help="folder with images/, cams/ (the given cameras) and masks/")
    p.add_argument("--scale", type=float, default=1.0, help="image scale for reconstruct")
    p.add_argument("--given-cameras", action="store_true", help="also reconstruct from the given cameras")
    p.add_argument("--threads", type=int, default=-1, help="COLMAP's threads (-1: all cores; 1: repeatable)")
    p.add_argument("--seed", type=int, default=0, help="COLMAP's random seed")
    p.add_argument("--sfm-only", action="store_true", help="cameras only: no reconstruct")
    p.add_argument("--work", default=os.path.join(tempfile.gettempdir(), "rmvsnet_sfm_real"))
    a = p.parse_args()
    given = Path(a.scene)
    work = Path(a.work)
    photos = work / "photos"
    if not photos.is_dir():  # the photos alone: no cams/, no pair.txt
        shutil.copytree(given / "images", photos)
    t0, c0 = time.time(), time.process_time()
    rep = run_sfm(photos, work / "colmap", work / "sfm_scene", progress=lambda _: None, num_threads=a.threads,
                  seed=a.seed)
    t_sfm, c_sfm = time.time() - t0, time.process_time() - c0
    print(rep.summary())
    n, rot, pos = camera_errors(given, work / "sfm_scene")
    if a.sfm_only:
        print("| registered | max rotation error (°) | max centre error / spread | reprojection (px) | model from | "
              "SfM wall s | SfM CPU s |")
        print(f"| {rep.num_registered}/{rep.num_images} | {rot:.3f} | {100 * pos:.2f} % | "
              f"{rep.reprojection_error:.3f} | {rep.mapper} | {t_sfm:.0f} | {c_sfm:.0f} |")
        return
    model = load_pretrained("gru")
    opts = ReconstructOptions()
    opts.depth.scale = a.scale
    t0 = time.time()
    res = reconstruct(Scene.from_folder(work / "sfm_scene"), work / "rec", model, opts, progress=False)
    t_rec = time.time() - t0
    pts, _ = read_ply(res.ply)
    s, R, t = similarity_to_given(given, work / "sfm_scene")
    pts_g = (s[0] * torch.from_numpy(pts).double() @ R[0].T + t[0]).numpy()
    all_views = sorted(p.stem for p in (given / "masks").glob("*.png"))
    inside, cov = mask_scores(pts_g, given, all_views)
    print(f"\n{given.name}: {len(all_views)} photos, SfM then reconstruct at scale {a.scale} (defaults)")
    print("| registered | max rotation error (°) | max centre error / spread | reprojection (px) | model from | "
          "fused points | inside every mask | mask coverage mean (min) | SfM wall s | SfM CPU s | reconstruct s |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    print(f"| {rep.num_registered}/{rep.num_images} | {rot:.3f} | {100 * pos:.2f} % | {rep.reprojection_error:.3f} | "
          f"{rep.mapper} | {len(pts)} | {100 * inside:.1f} % | {100 * np.mean(cov):.1f} % ({100 * min(cov):.1f} %) | "
          f"{t_sfm:.0f} | {c_sfm:.0f} | {t_rec:.0f} |")
    print("per-view mask coverage:", " ".join(f"{100 * c:.0f}%" for c in cov))
    print(f"picture: {res.picture}; cloud: {res.ply}; views compared: {n}")
    if a.given_cameras:  # the same reconstruction from the data set's cameras, for reference
        t0 = time.time()
        ref = reconstruct(Scene.from_folder(given), work / "rec_given", model, opts, progress=False)
        pts_ref, _ = read_ply(ref.ply)
        inside, cov = mask_scores(pts_ref, given, all_views)
        print(f"given cameras: {len(pts_ref)} points, inside every mask {100 * inside:.1f} %, mask coverage "
              f"{100 * np.mean(cov):.1f} % ({100 * min(cov):.1f} %), reconstruct {time.time() - t0:.0f} s; "
              f"picture: {ref.picture}")


if __name__ == "__main__":
    main()
