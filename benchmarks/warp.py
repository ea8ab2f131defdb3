"""The plane-sweep warp of one source's features onto a chunk of planes, three ways, float32, CPU:

* ``warp_perspective``: :func:`rmvsnet.geometry.warp_to_planes`, the reference (Kornia's
  ``warp_perspective(src, H⁻¹)`` on a batch of the source repeated per plane, then the validity mask);
* ``remap stacked``: :func:`rmvsnet.geometry.remap_to_planes`, what the models' variance cost and the engine's
  torch backend use (Kornia's ``remap`` once over the planes stacked along the height);
* ``grid_sample stacked``: the same samples by ``torch.nn.functional.grid_sample`` called directly (the
  hand-written path the torch backend used before), to show what Kornia's wrapper costs.

Every variant includes computing the homographies, the coordinates and the mask from the cameras (Kornia
``PinholeCamera`` s). DTU-like 2-view rig (``benchmarks/memory.py``), features at the given size (e.g.
160×128 features = a 640×512 image), process CPU milliseconds per call (a loaded machine does not inflate
them; with 1 thread they are the call's cost), medians of ``--repeats`` interleaved runs, forward only, and
forward + backward (gradient w.r.t. the features, as in training) with ``--backward``. Prints the largest difference of
the variants from the reference.

Usage::

    python benchmarks/warp.py --sizes 160x128,400x300 --chunks 4,8 --threads 1
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
from pathlib import Path

import torch
import torch.nn.functional as F

sys.path.insert(0, str(Path(__file__).resolve().parent))
from memory import synthetic_rig  # noqa: E402

from rmvsnet.geometry import (  # noqa: E402
    depth_hypotheses,
    intrinsics_scale,
    plane_sweep_samples,
    remap_to_planes,
    to_pinhole_camera,
    warp_to_planes,
)


def grid_sample_stacked(src, ref_cam, src_cam, depths):
    """Hand-written: the coordinates stacked along the height, invalid ones far outside, one grid_sample."""
    B, C, h, w = src.shape
    _, coords, valid = plane_sweep_samples(ref_cam, src_cam, depths, out_size=(h, w), src_size=(h, w))
    grid = coords * coords.new_tensor([2.0 / (w - 1), 2.0 / (h - 1)]) - 1.0
    grid = grid.masked_fill(~valid[..., None], -4.0).reshape(B, -1, w, 2)
    out = F.grid_sample(src, grid, mode="bilinear", padding_mode="zeros", align_corners=True)
    return out.view(B, C, depths.shape[1], h, w), valid


VARIANTS = {"warp_perspective (reference)": warp_to_planes, "remap stacked (shipped)": remap_to_planes,
            "grid_sample stacked (hand-written)": grid_sample_stacked}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--sizes", default="160x128,400x300", help="feature-map WxH,...")
    ap.add_argument("--chunks", default="4,8", help="planes per call,...")
    ap.add_argument("--channels", type=int, default=32)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--backward", action="store_true", help="also time forward + backward")
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    modes = ["forward"] + (["forward+backward"] if args.backward else [])
    print(f"plane-sweep warp, {args.channels} channels, float32, {args.threads} thread(s), median of {args.repeats}, "
          f"load {os.getloadavg()[0]:.1f}")
    print(f"{'features':>9} {'planes':>6} {'mode':>16} | " + " | ".join(f"{k:>34}" for k in VARIANTS)
          + " | max |diff| vs reference")
    for size in args.sizes.split(","):
        w, h = (int(x) for x in size.split("x"))
        _, K, E = synthetic_rig(2, 4 * w, 4 * h)
        K_feat = intrinsics_scale(K[0].float(), 0.25)
        E = E[0].float()
        cams = [to_pinhole_camera(K_feat[v : v + 1], E[v : v + 1], h, w) for v in range(2)]
        all_depths = depth_hypotheses(425.0, 935.0, 256).float()
        src = torch.rand(1, args.channels, h, w, generator=torch.Generator().manual_seed(0))
        for chunk in (int(c) for c in args.chunks.split(",")):
            depths = all_depths[:, 128 : 128 + chunk]
            ref_out = warp_to_planes(src, *cams, depths)[0]
            diffs = [float((fn(src, *cams, depths)[0] - ref_out).abs().max()) for fn in VARIANTS.values()]
            for mode in modes:
                times: dict[str, list[float]] = {k: [] for k in VARIANTS}
                for _ in range(args.repeats + 1):  # the first round warms up
                    for name, fn in VARIANTS.items():
                        x = src.clone().requires_grad_(mode != "forward")
                        t0 = time.process_time()
                        out = fn(x, *cams, depths)[0]
                        if mode != "forward":
                            out.square().sum().backward()
                        times[name].append(time.process_time() - t0)
                cells = " | ".join(f"{statistics.median(t[1:]) * 1e3:27.1f} CPU ms" for t in times.values())
                print(f"{w:>4}x{h:<4} {chunk:>6} {mode:>16} | {cells} | "
                      + ", ".join(f"{d:.1e}" for d in diffs[1:]), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
