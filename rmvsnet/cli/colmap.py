"""``rmvsnet colmap SPARSE_DIR IMAGES_DIR -o SCENE``: an undistorted COLMAP model → rmvsnet scene."""

from __future__ import annotations

import argparse

from rmvsnet.cli._common import float_range, int_range, num_depth_type

#: what a converted scene holds (``colmap`` and ``sfm`` write it)
SCENE_WRITES = ("images", "cams", "pair.txt", "views.json")


def add_parser(subparsers) -> argparse.ArgumentParser:
    p = subparsers.add_parser(
        "colmap",
        help="convert an undistorted COLMAP model (binary or text) into a scene (images/, cams/, pair.txt)",
        description="Convert a COLMAP sparse model with pinhole cameras and its images into the plain scene "
        "layout. Views are numbered in sorted order of the COLMAP image names (views.json keeps the mapping); "
        "images the model does not register are skipped. Distorted cameras must be undistorted first "
        "(rmvsnet sfm does it, or colmap image_undistorter).",
    )
    p.add_argument("sparse", metavar="SPARSE_DIR", help="COLMAP model folder (cameras, images, points3D .bin/.txt)")
    p.add_argument("images", metavar="IMAGES_DIR", help="the images the model was built from")
    p.add_argument("-o", "--out", required=True, metavar="SCENE", help="scene folder to write")
    p.add_argument("--num-depth", type=num_depth_type, help="depth planes D for every view (default: from resolution)")
    p.add_argument("--num-sources", type=int_range(1, 1024), default=10, help="source views per view")
    p.add_argument("--depth-margin", type=float_range(0, 10),
                   help="widen each view's 1-99 %% sparse depth range by this fraction of its inverse-depth "
                        "range per side (default: rmvsnet.data.colmap_import.DEPTH_MARGIN, 0.25)")
    return p


def run(args: argparse.Namespace) -> int:
    from rmvsnet.data.colmap_import import DEPTH_MARGIN, colmap_to_scene
    from rmvsnet.data.outputs import check_output_folder

    # the scene written must not land on the model or the images (-o PROJECT with PROJECT/images)
    check_output_folder(args.out, inputs=[args.sparse, args.images], writes=SCENE_WRITES)
    margin = DEPTH_MARGIN if args.depth_margin is None else args.depth_margin
    report = colmap_to_scene(args.sparse, args.images, args.out, num_depth=args.num_depth,
                             num_sources=args.num_sources, depth_margin=margin)
    print(report.summary())
    return 0
