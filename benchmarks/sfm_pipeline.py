"""Photos only → ``rmvsnet reconstruct PHOTOS_DIR -o OUT`` (SfM with pycolmap on the CPU, then depth,
refinement, filtering and fusion with the shipped GRU) against the ground truth of generated scenes, next to
``rmvsnet reconstruct SCENE`` from the true cameras.

Cameras: the errors of ``sfm_cameras.py`` (centres after the camera-centre similarity, over the spread;
rotations gauge-free). Cloud: the SfM cloud is mapped into the GT frame by the same similarity
(``similarity_from_points`` on the camera centres; no ICP), then scored against the scene's ``gt.ply``
(``evaluate_clouds``) at τ = 0.5 % and 1 % of view 0's depth range (its GT cam file), distances capped
at 20 τ. ``--mixed`` adds, per seed, a folder of mixed sizes and orientations: view 1 turned to portrait
(pixels rotated 90°), view 3 a JPEG stored sideways with only its EXIF orientation tag to turn it upright
(COLMAP ignores the tag), the rest landscape PNGs; its GT cameras follow the pixels SfM reads.

    python benchmarks/sfm_pipeline.py --seeds 50000,50001 --kind objects --size 640x480 --views 8 --scale 0.5 --mixed
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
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

from rmvsnet.cli import main as cli  # noqa: E402
from rmvsnet.data.io import read_cam, write_cam  # noqa: E402
from rmvsnet.data.synthetic import generate_scene  # noqa: E402
from rmvsnet.pipeline.evaluation import evaluate_clouds  # noqa: E402
from rmvsnet.pipeline.pointcloud import read_ply  # noqa: E402

EXIF_ORIENTATION = 0x0112
# camera frame of a photo turned 90° counter-clockwise (PIL ROTATE_90): x' = y, y' = -x
TURN = np.array([[0.0, 1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])


def mixed_photos(gt_dir: Path, photos: Path, gt_mixed: Path, portrait: int = 1, exif_view: int = 3) -> None:
    """The scene's photos with view ``portrait`` turned to portrait (its GT camera, in ``gt_mixed/cams``,
    is that of the pixels SfM reads: see below) and view ``exif_view`` a JPEG stored sideways with EXIF orientation 6
    (upright once the tag is applied: its GT camera is the scene's)."""
    photos.mkdir(parents=True)
    (gt_mixed / "cams").mkdir(parents=True)
    for img in sorted((gt_dir / "images").iterdir()):
        v, cam = int(img.stem), read_cam(gt_dir / "cams" / f"{img.stem}_cam.txt")
        if v == portrait:
            with Image.open(img) as im:
                W, H = im.size
                im.transpose(Image.Transpose.ROTATE_90).save(photos / img.name)
            # SfM reads a minority-orientation photo turned a further quarter anticlockwise (one camera for
            # all), so the scene holds this view turned 180° from the render: its GT camera, rolled twice
            K = cam.intrinsic.copy()
            cam.intrinsic = np.array([[K[0, 0], 0, W - 1 - K[0, 2]], [0, K[1, 1], H - 1 - K[1, 2]], [0, 0, 1.0]])
            E = cam.extrinsic.copy()
            E[:3] = TURN @ TURN @ E[:3]
            cam.extrinsic = E
        elif v == exif_view:
            exif = Image.Exif()
            exif[EXIF_ORIENTATION] = 6  # "turn 90° clockwise to view": the pixels are stored turned anticlockwise
            with Image.open(img) as im:
                im.convert("RGB").transpose(Image.Transpose.ROTATE_90).save(photos / f"{img.stem}.jpg",
                                                                            quality=95, exif=exif)
        else:
            shutil.copy(img, photos / img.name)
        write_cam(gt_mixed / "cams" / f"{img.stem}_cam.txt", cam)


def run_cli(argv: list[str]) -> tuple[float, str]:
    out, err = io.StringIO(), io.StringIO()
    t = time.time()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        rc = cli(argv)
    if rc != 0:
        raise SystemExit(f"rmvsnet {' '.join(argv)} failed ({rc}):\n{err.getvalue()[-2000:]}")
    return time.time() - t, out.getvalue()


def scores(pts: np.ndarray, gt: np.ndarray, rng: float) -> list[dict]:
    return [evaluate_clouds(pts, gt, tau=f * rng, max_dist=20 * f * rng) for f in (0.005, 0.01)]


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--seeds", default="50000,50001")
    p.add_argument("--size", default="640x480")
    p.add_argument("--views", type=int, default=8)
    p.add_argument("--kind", default="objects")
    p.add_argument("--scale", type=float, default=0.5, help="reconstruct --scale (every run)")
    p.add_argument("--mixed", action="store_true", help="also a folder of mixed sizes and orientations per seed")
    p.add_argument("--work", default=os.path.join(tempfile.gettempdir(), "rmvsnet_sfm_pipeline"))
    a = p.parse_args()
    W, H = map(int, a.size.split("x"))
    common = ["--scale", str(a.scale), "--threads", "1"]
    rows = []
    for seed in map(int, a.seeds.split(",")):
        root = Path(a.work) / f"{a.kind}_{a.views}_{seed}_{W}x{H}"
        gt_dir = root / "scene"
        if not (gt_dir / "pair.txt").exists():
            generate_scene(gt_dir, seed=seed, num_views=a.views, size=(W, H), kind=a.kind)
        gt, _ = read_ply(gt_dir / "gt.ply")
        cam0 = read_cam(gt_dir / "cams" / "00000000_cam.txt")
        rng = cam0.depth_range()[1] - cam0.depth_range()[0]
        out = root / "rec_gt"
        shutil.rmtree(out, ignore_errors=True)
        secs, _ = run_cli(["reconstruct", str(gt_dir), "-o", str(out), *common])
        pts, _ = read_ply(out / "fused.ply")
        rows.append((seed, "GT cameras", "-", len(pts), scores(pts, gt, rng), None, secs))
        cases = [("photos, one size", gt_dir / "images", gt_dir)]
        if a.mixed:
            photos, gt_mixed = root / "photos_mixed", root / "gt_mixed"
            shutil.rmtree(photos, ignore_errors=True)
            shutil.rmtree(gt_mixed, ignore_errors=True)
            mixed_photos(gt_dir, photos, gt_mixed)
            cases.append(("photos, portrait + EXIF-rotated JPEG", photos, gt_mixed))
        for name, photos, gt_cams in cases:
            out = root / ("rec_photos" if photos == gt_dir / "images" else "rec_mixed")
            shutil.rmtree(out, ignore_errors=True)
            secs, stdout = run_cli(["reconstruct", str(photos), "-o", str(out), *common])
            turned = json.loads((out / "scene" / "sfm.json").read_text()).get("turned_half", [])
            if turned:  # SfM turned these 180° back (the portrait view): the render's own camera again
                seen = root / "gt_mixed_seen"
                shutil.rmtree(seen, ignore_errors=True)
                shutil.copytree(gt_cams, seen)
                for n in turned:
                    shutil.copy(gt_dir / "cams" / f"{Path(n).stem}_cam.txt", seen / "cams" / f"{Path(n).stem}_cam.txt")
                gt_cams = seen
            n, rot, pos = camera_errors(gt_cams, out / "scene")
            s, R, t = similarity_to_given(gt_cams, out / "scene")
            pts, _ = read_ply(out / "fused.ply")
            pts = (s[0] * torch.from_numpy(pts).double() @ R[0].T + t[0]).numpy()
            reg = f"{n}/{len(list(photos.iterdir()))}"
            rows.append((seed, name, reg, len(pts), scores(pts, gt, rng), (rot, pos), secs))
            print(stdout.strip().splitlines()[-1], flush=True)
    print(f"\n{a.kind} scenes {a.seeds}, {W}x{H}, {a.views} views, rmvsnet reconstruct --scale {a.scale} (defaults "
          "otherwise); tau = 0.5 % / 1 % of view 0's depth range, distances capped at 20 tau; SfM cloud mapped by "
          "the camera-centre similarity")
    print("| seed | input | registered | points | F-score 0.5 % / 1 % | precision / recall at 1 % | "
          "max rotation error (°) | max centre error / spread | wall s (SfM + MVS) |")
    print("|---|---|---|---|---|---|---|---|---|")
    for seed, name, reg, n, m, cam, secs in rows:
        c = f"{cam[0]:.3f} | {100 * cam[1]:.2f} %" if cam else "– | –"
        print(f"| {seed} | {name} | {reg} | {n} | {m[0]['fscore']:.3f} / {m[1]['fscore']:.3f} | "
              f"{m[1]['precision']:.3f} / {m[1]['recall']:.3f} | {c} | {secs:.0f} |")


if __name__ == "__main__":
    main()
