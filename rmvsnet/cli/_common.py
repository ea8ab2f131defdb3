"""Arguments shared by ``depth``, ``reconstruct`` and ``demo``."""

from __future__ import annotations

import argparse

from rmvsnet.errors import InputError

REGULARIZERS = ("gru", "cnn3d", "spatial", "wta", "zncc")


def positive_int(s: str) -> int:
    try:
        v = int(s)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {s!r}") from None
    if v <= 0:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {v}")
    return v


def positive_float(s: str) -> float:
    try:
        v = float(s)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive number, got {s!r}") from None
    if not v > 0 or v == float("inf"):
        raise argparse.ArgumentTypeError(f"expected a positive number, got {s}")
    return v


def add_depth_arguments(p: argparse.ArgumentParser, upsample: int = 1) -> None:
    p.add_argument("--views", type=positive_int, default=5, help="views per reference incl. itself (default 5)")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--num-depth", type=positive_int, help="depth planes D (default: the cam file's, else --auto-depth)")
    g.add_argument("--auto-depth", action="store_true", help="D from the image resolution (paper supplementary)")
    p.add_argument("--uniform-depth", action="store_true", help="uniform instead of inverse-depth hypotheses")
    p.add_argument("--regularizer", choices=REGULARIZERS, default="gru", help="cost regularizer (default gru)")
    p.add_argument("--weights", help="weights file (.pt or Lightning .ckpt), or 'authors-dtu' (the R-MVSNet "
                   "authors' DTU-trained network, shipped); default: the shipped ones of --regularizer")
    p.add_argument("--refine", action=argparse.BooleanOptionalAction, default=True,
                   help="variational depth refinement (default on)")
    p.add_argument("--upsample", type=positive_int, default=upsample,
                   help=f"upsample depth before refinement (paper T&T: 2; default {upsample})")
    p.add_argument("--scale", type=float, default=1.0, help="resize input images by this factor first")
    p.add_argument("--chunk", type=positive_int, default=4, help="depth planes per streaming step")
    p.add_argument("--max-memory", type=positive_float, metavar="GB",
                   help="memory budget of the network's inference: sweep the image in overlapping tiles sized "
                        "to fit (gru, spatial, wta; any image size)")
    p.add_argument("--tile", type=positive_int, metavar="PX", help="tile side in image pixels (overrides --max-memory)")
    p.add_argument("--threads", type=positive_int, help="torch CPU threads")


def depth_options(args: argparse.Namespace):
    from rmvsnet.geometry.refinement import RefinementConfig
    from rmvsnet.pipeline.depth import DepthOptions

    if not args.scale > 0:
        raise InputError(f"--scale must be > 0, got {args.scale}")
    if args.views < 2:
        raise InputError(f"--views must be at least 2 (reference + one source), got {args.views}")
    if args.threads:
        import torch

        torch.set_num_threads(args.threads)
    return DepthOptions(
        num_views=args.views,
        num_depth=args.num_depth,
        auto_depth=args.auto_depth,
        inverse_depth=not args.uniform_depth,
        chunk=args.chunk,
        scale=args.scale,
        refine=args.refine,
        refinement=RefinementConfig(upsample=args.upsample),
        max_memory_gb=args.max_memory,
        tile=args.tile,
    )


def load_model(regularizer: str, weights: str | None):
    from rmvsnet.weights import load_weights_option

    return load_weights_option(regularizer, weights)
