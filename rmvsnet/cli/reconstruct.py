"""``rmvsnet reconstruct SCENE -o OUT``: depth → refine → filter → fuse → ``OUT/fused.ply``.

Given a folder of photos instead of a scene, structure from motion runs first, into ``OUT/scene``."""

from __future__ import annotations

import argparse
import sys

from rmvsnet.cli._common import (
    add_depth_arguments,
    depth_options,
    float_range,
    int_range,
    load_model,
)
from rmvsnet.cli._engine import add_engine_arguments, apply_engine_options, engine_device

#: the geometric filter checks a view against at most this many sources
#: (``rmvsnet.pipeline.reconstruct.ReconstructOptions.max_sources``)
MAX_SOURCES = 10


def add_parser(sub) -> None:
    p = sub.add_parser("reconstruct", help="scene → fused coloured point cloud (OUT/fused.ply)",
                       description="Per-view depth (resumable), refinement, photometric + geometric filtering, "
                       "visibility-based fusion; writes OUT/fused.ply, OUT/fused.png and per-view PFM/PNG maps. "
                       "Given a folder of photos (JPEG/PNG, no cams/), runs structure from motion first "
                       "(as rmvsnet sfm, into OUT/scene; reused on a re-run).")
    p.add_argument("scene", help="scene folder, or a folder of photos (directly or in images/)")
    p.add_argument("-o", "--out", required=True, help="output folder")
    add_depth_arguments(p, upsample=2)  # fused clouds from 1/4-resolution maps are too sparse
    add_engine_arguments(p)
    p.add_argument("--prob-thresh", type=float_range(0, 1, hi_open=True),
                   help="photometric filter: min probability (default: by model, gru 0.1 (tuned; the paper's "
                   "0.3), spatial/wta 0.3, cnn3d and cnn3d-window 0.8 as MVSNet, zncc 0.1)")
    p.add_argument("--min-consistent", type=int_range(1, MAX_SOURCES), default=1,
                   help="geometric filter: min consistent views among a view's (at most 10) sources (tuned; "
                   "the paper's 3 is for DTU's 49 views with 10 sources)")
    p.add_argument("--reproj-px", type=float_range(0.001, 1000), default=1.0,
                   help="geometric filter: max reprojection error px")
    p.add_argument("--rel-depth", type=float_range(1e-6, 1), default=0.01,
                   help="geometric filter: max relative depth diff")
    p.add_argument("--no-photometric", action="store_true", help="skip the photometric filter (ablation)")
    p.add_argument("--no-geometric", action="store_true", help="skip the geometric filter (ablation)")
    p.add_argument("--no-visibility", action="store_true", help="plain union instead of visibility fusion (ablation)")
    from rmvsnet.cli.sfm import add_sfm_arguments

    add_sfm_arguments(p, prefix="sfm-")  # used when SCENE is a folder of photos


def run(args: argparse.Namespace) -> int:
    engine_device(args)  # --device cuda without CUDA fails before anything is read
    from rmvsnet.data.scene import Scene
    from rmvsnet.pipeline.photos import find_photos, reconstruct_photos
    from rmvsnet.pipeline.reconstruct import PROB_THRESHOLDS, ReconstructOptions, reconstruct

    depth = depth_options(args)
    apply_engine_options(args, depth)
    opts = ReconstructOptions(
        depth=depth,
        prob_thresh=args.prob_thresh if args.prob_thresh is not None else PROB_THRESHOLDS[args.regularizer],
        min_consistent=args.min_consistent,
        reproj_px=args.reproj_px, rel_depth=args.rel_depth, photometric_filter=not args.no_photometric,
        geometric_filter=not args.no_geometric, visibility_fusion=not args.no_visibility,
    )
    photos = find_photos(args.scene)
    if photos is not None:
        from rmvsnet.cli.sfm import sfm_options

        res = reconstruct_photos(photos, args.out, load_model(args.regularizer, args.weights), opts,
                                 sfm_options=sfm_options(args), say=lambda line: print(line, file=sys.stderr))
        print(res.summary())
        return 0
    from rmvsnet.pipeline.depth import check_depth_output
    from rmvsnet.pipeline.reconstruct import RECONSTRUCT_WRITES

    check_depth_output(args.scene, args.out, RECONSTRUCT_WRITES)  # before the scene is read
    scene = Scene.from_folder(args.scene)
    model = load_model(args.regularizer, args.weights)
    res = reconstruct(scene, args.out, model, opts)
    print(f"fused {res.num_points} points from {len(res.views)} views -> {res.ply} (picture: {res.picture})")
    return 0
