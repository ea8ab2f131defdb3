"""``rmvsnet export-colmap SCENE DEPTHS_DIR -o OUT``: depth maps → COLMAP dense workspace."""

from __future__ import annotations

import argparse

from rmvsnet.cli._common import float_range


def add_parser(subparsers) -> argparse.ArgumentParser:
    p = subparsers.add_parser(
        "export-colmap",
        help="write rmvsnet depth maps as a COLMAP dense workspace (for COLMAP's fusion / meshing)",
        description="Write OUT/images, OUT/sparse, OUT/stereo/depth_maps and normal_maps (*.geometric.bin), "
        "patch-match.cfg and fusion.cfg from the depth maps of `rmvsnet depth` or `reconstruct`. Then e.g. "
        "`colmap stereo_fusion --workspace_path OUT --output_path fused.ply` (or pycolmap.stereo_fusion).",
    )
    p.add_argument("scene", metavar="SCENE", help="the scene the depth maps were computed for")
    p.add_argument("depths", metavar="DEPTHS_DIR", help="folder with {v:08d}_refined.pfm / _init.pfm (or its parent)")
    p.add_argument("-o", "--out", required=True, metavar="OUT", help="workspace folder to write")
    p.add_argument("--kind", choices=("refined", "init"),
                   help="which depth map to export (default: refined where present, else init)")
    p.add_argument("--min-prob", type=float_range(0, 1, hi_open=True),
                   help="drop pixels whose probability (_prob.pfm) is below this (e.g. 0.3, the paper's filter)")
    p.add_argument("--photometric", action="store_true", help="also write *.photometric.bin maps")
    return p


def run(args: argparse.Namespace) -> int:
    from rmvsnet.data.colmap_export import export_colmap_dense
    from rmvsnet.data.outputs import check_output_folder, scene_inputs

    roots, inputs = scene_inputs(args.scene)
    check_output_folder(args.out, roots, [*inputs, args.depths],
                        writes=("images", "sparse", "stereo", "patch-match.cfg", "fusion.cfg"))
    kinds = (args.kind,) if args.kind else ("refined", "init")
    types = ("geometric", "photometric") if args.photometric else ("geometric",)
    report = export_colmap_dense(args.scene, args.depths, args.out, depth_kinds=kinds,
                                 min_probability=args.min_prob, input_types=types)
    print(report.summary())
    return 0
