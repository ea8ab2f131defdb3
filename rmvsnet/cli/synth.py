"""``rmvsnet synth OUT``: render a synthetic scene with exact ground truth (plain scene layout)."""

from __future__ import annotations

import argparse
import re

from rmvsnet.cli._common import SEED, float_range, int_range, num_depth_type
from rmvsnet.errors import InputError

#: the largest --size side (pixels)
MAX_SIDE = 16384

_SIZE = re.compile(r"\s*(\d+)\s*[xX×]\s*(\d+)\s*")


def parse_size(text: str) -> tuple[int, int]:
    """``"WxH"`` → (W, H); anything else raises :class:`InputError`.

    Example:
        >>> parse_size("320x256")
        (320, 256)
    """
    m = _SIZE.fullmatch(text)
    if not m:
        raise InputError(f"--size must be WxH in pixels (e.g. 320x256), got {text!r}")
    w, h = int(m.group(1)), int(m.group(2))
    if w < 8 or h < 8:
        raise InputError(f"--size must be at least 8x8 pixels, got {text!r}")
    if w > MAX_SIDE or h > MAX_SIDE:
        raise InputError(f"--size must be at most {MAX_SIDE}x{MAX_SIDE} pixels, got {text!r}")
    return w, h


def add_parser(subparsers) -> argparse.ArgumentParser:
    p = subparsers.add_parser(
        "synth",
        help="render a synthetic scene with exact ground truth (images, cams, GT depths, masks, pair.txt, gt.ply)",
        description="Render a synthetic multi-view scene with exact ground truth into OUT (plain scene layout).",
    )
    p.add_argument("out", metavar="OUT", help="output scene folder")
    p.add_argument("--seed", type=SEED, default=0, help="scene seed")
    p.add_argument("--views", type=int_range(2, 1000), default=5, help="number of views")
    p.add_argument("--size", default="320x256", help=f"image size WxH, each side 8..{MAX_SIDE}")
    p.add_argument("--kind", choices=("ring", "walk", "stereo", "objects", "wide", "lowtex", "repeat"), default="ring",
                   help="ring: DTU-like inward ring; walk: street walk-through (wide depth range); "
                        "stereo: rectified small-baseline views; objects, wide, lowtex, repeat: the benchmark "
                        "families (rmvsnet.data.synthetic.scenes)")
    p.add_argument("--num-depth", type=num_depth_type, default=128, help="DEPTH_NUM written into the cams")
    p.add_argument("--jpg", action="store_true", help="write JPEG images instead of PNG")
    p.add_argument("--no-jitter", action="store_true", help="no per-view photometric variation")
    p.add_argument("--supersample", type=int_range(1, 8), default=2, help="sub-pixel rays per axis for colour")
    p.add_argument("--gt-points", type=int_range(1, 10_000_000), default=100_000, help="points in gt.ply")
    p.add_argument("--unit-scale", type=float_range(1e-6, 1e6), default=1.0,
                   help="multiply every length, e.g. 1000 for millimetre-like depth ranges")
    return p


def run(args: argparse.Namespace) -> int:
    from rmvsnet.data.synthetic import describe_scene, generate_scene, render_memory_bytes
    from rmvsnet.inference import device_memory_bytes

    size = parse_size(args.size)
    need, avail = render_memory_bytes(size, args.supersample), device_memory_bytes("cpu")
    if avail is not None and need > 0.9 * avail:  # refused before anything is rendered or written
        raise InputError(f"--size {size[0]}x{size[1]} with --supersample {args.supersample} needs about "
                         f"{need / 1e9:.1f} GB to render a view but {avail / 1e9:.1f} GB are available; pass a smaller "
                         "--size or --supersample")
    out = generate_scene(args.out, seed=args.seed, num_views=args.views, size=size, kind=args.kind,
                         num_depth=args.num_depth, image_format="jpg" if args.jpg else "png",
                         photometric_jitter=0.0 if args.no_jitter else 1.0, supersample=args.supersample,
                         gt_points=args.gt_points, unit_scale=args.unit_scale)
    print(describe_scene(out))
    return 0
