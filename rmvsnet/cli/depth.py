"""``rmvsnet depth SCENE -o OUT``: per-view depth and probability maps (MVSNet-compatible PFMs + PNGs)."""

from __future__ import annotations

import argparse

from rmvsnet.cli._common import VIEW_ID, add_depth_arguments, depth_options, load_model
from rmvsnet.cli._engine import add_engine_arguments, apply_engine_options, engine_device


def add_parser(sub) -> None:
    p = sub.add_parser("depth", help="depth + probability maps per reference view",
                       description="Writes OUT/depths/{v:08d}_init.pfm, _prob.pfm (and _refined.pfm) plus PNGs.")
    p.add_argument("scene", help="scene folder (images/, cams/, pair.txt) or a BlendedMVS scene")
    p.add_argument("-o", "--out", required=True, help="output folder")
    p.add_argument("--ref", type=VIEW_ID, nargs="+", help="reference view ids (default: all)")
    add_depth_arguments(p)
    add_engine_arguments(p)


def run(args: argparse.Namespace) -> int:
    engine_device(args)  # --device cuda without CUDA fails before anything is read
    from rmvsnet.data.scene import Scene
    from rmvsnet.pipeline.depth import check_depth_output, run_depth

    check_depth_output(args.scene, args.out)  # -o SCENE (or around it) is refused before anything is read
    opts = depth_options(args)
    apply_engine_options(args, opts)
    scene = Scene.from_folder(args.scene)
    model = load_model(args.regularizer, args.weights)
    done = run_depth(scene, args.out, args.ref, model, opts)
    print(f"wrote depth maps of {len(done)} views to {args.out}/depths")
    return 0
