"""``rmvsnet sfm IMAGES_DIR -o SCENE``: photos → calibrated scene with pycolmap on the CPU."""

from __future__ import annotations

import argparse
import sys

from rmvsnet.cli._common import SEED, int_range, num_depth_type

CAMERA_MODELS = ("SIMPLE_PINHOLE", "PINHOLE", "SIMPLE_RADIAL", "RADIAL", "OPENCV", "FULL_OPENCV")


def add_sfm_arguments(p: argparse.ArgumentParser, prefix: str = "") -> None:
    """The SfM choices ``sfm`` and ``reconstruct`` (given photos) share; ``prefix`` names them there."""
    p.add_argument(f"--{prefix}matcher", dest="sfm_matcher", choices=("auto", "exhaustive", "sequential"),
                   default="auto", help="feature matching: all pairs, or each photo with the next 10 in name order "
                   "(a video, a walk); auto: all pairs up to 30 photos")
    p.add_argument(f"--{prefix}mapper", dest="sfm_mapper", choices=("auto", "global", "incremental"), default="auto",
                   help="global (GLOMAP) or incremental mapping; auto: global from calibrated focal lengths and from "
                   "COLMAP's guess, the model that explains the verified matches kept, then incremental when photos "
                   "are left out")
    p.add_argument("--shared-intrinsics", choices=("auto", "yes", "no"), default="auto",
                   help="one camera for all photos (one device, fixed zoom); auto: when all have one size and the "
                   "same EXIF make, model and focal length")
    p.add_argument(f"--{prefix}parallel", dest="sfm_parallel", action="store_true",
                   help="match and map on every core too: faster on many cores, but two runs on the same photos can "
                   "end with different cameras (default: only the feature extraction uses every core, and a run "
                   "repeats exactly)")


def sfm_options(args: argparse.Namespace) -> dict:
    """run_sfm keyword arguments from :func:`add_sfm_arguments`' options."""
    shared = "no" if getattr(args, "per_image_camera", False) else args.shared_intrinsics
    return {"matcher": args.sfm_matcher, "mapper": args.sfm_mapper, "shared_intrinsics": shared,
            "repeatable": not args.sfm_parallel}


def add_parser(subparsers) -> argparse.ArgumentParser:
    p = subparsers.add_parser(
        "sfm",
        help="structure from motion on a folder of photos (pycolmap, CPU), then convert to a scene",
        description="Run COLMAP's SIFT extraction, matching, global mapping (GLOMAP, from two focal length "
        "estimates, the candidate that explains the verified matches kept, a dense photo-consistency check "
        "where candidates disagree; incremental mapping, then "
        "again with relaxed thresholds, when photos are left out), every verified match triangulated from the kept "
        "poses with a robust bundle adjustment, and undistortion "
        "(pycolmap, CPU) on IMAGES_DIR, then write the scene to SCENE (images/, cams/, pair.txt, views.json). "
        "COLMAP's files stay in SCENE/colmap/. Next: rmvsnet reconstruct SCENE -o OUT.",
    )
    p.add_argument("images", metavar="IMAGES_DIR", help="folder of overlapping photos (PNG/JPEG/TIFF/BMP)")
    p.add_argument("-o", "--out", required=True, metavar="SCENE", help="scene folder to write")
    p.add_argument("--camera-model", choices=CAMERA_MODELS, default="SIMPLE_RADIAL",
                   help="camera model estimated by SfM; undistortion makes it pinhole")
    add_sfm_arguments(p)
    p.add_argument("--per-image-camera", action="store_true",
                   help="the same as --shared-intrinsics no (one camera per photo: zoom, several devices)")
    p.add_argument("--max-image-size", type=int_range(16, 1 << 16), default=3200,
                   help="feature extraction downsizes larger photos to this")
    p.add_argument("--work-dir", help="folder for COLMAP's files (default: SCENE/colmap)")
    p.add_argument("--num-depth", type=num_depth_type, help="depth planes D for every view (default: from resolution)")
    p.add_argument("--num-sources", type=int_range(1, 1024), default=10, help="source views per view")
    p.add_argument("--seed", type=SEED, default=0, help="COLMAP's random seed")
    p.add_argument("--verbose", action="store_true", help="show COLMAP's own log")
    return p


def run(args: argparse.Namespace) -> int:
    from pathlib import Path

    from rmvsnet.cli.colmap import SCENE_WRITES
    from rmvsnet.data.outputs import check_output_folder
    from rmvsnet.pipeline.sfm import run_sfm

    check_output_folder(args.out, inputs=[args.images], writes=(*SCENE_WRITES, "colmap"))
    if args.work_dir:
        check_output_folder(args.work_dir, inputs=[args.images])
    report = run_sfm(args.images, args.work_dir or Path(args.out) / "colmap", args.out,
                     camera_model=args.camera_model, **sfm_options(args),
                     max_image_size=args.max_image_size, num_depth=args.num_depth, num_sources=args.num_sources,
                     verbose=args.verbose, seed=args.seed, progress=lambda line: print(line, file=sys.stderr))
    print(report.summary())
    return 0
