"""The depth engine's two backends side by side: process CPU seconds per plane of the sweep (wall in the
table too; CPU time is the fair measure on a shared machine) and of the feature stage through
:func:`rmvsnet.inference.infer`, interleaved (torch, native, torch, ...), medians; against the conv floor
(the regularizer's direct-convolution FLOPs per plane at this machine's best sustained channels-last conv
rate, measured before and after: ``benchmarks/flops.py``); and the backend that ``auto`` picks here
(:func:`rmvsnet.inference.choose_backend`, measured once and cached). Prints the native kernels' build
(instruction set and flags) and the load average.

Usage::

    python benchmarks/backends.py                          # 640x512, D=192, 5 views, 1 thread, 3 repeats
    python benchmarks/backends.py --size 1600x1200 --depth 256 --planes 32
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from flops import conv_throughput, regularizer_flops  # noqa: E402
from memory import synthetic_rig  # noqa: E402

from rmvsnet import native  # noqa: E402
from rmvsnet.geometry import depth_hypotheses  # noqa: E402
from rmvsnet.inference import choose_backend, infer  # noqa: E402
from rmvsnet.inference.select import backend_cache_path, measure_backends  # noqa: E402
from rmvsnet.models import RMVSNet  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--size", default="640x512", help="WxH")
    ap.add_argument("--depth", type=int, default=192, help="D")
    ap.add_argument("--views", type=int, default=5)
    ap.add_argument("--planes", type=int, default=None, help="planes swept per run (default: all D)")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    W, H = (int(x) for x in args.size.lower().split("x"))
    images, K, E = synthetic_rig(args.views, W, H)
    depths = depth_hypotheses(425.0, 935.0, args.depth).float()
    torch.manual_seed(0)
    model = RMVSNet().eval()
    planes = args.planes or args.depth
    names = ["torch", "native"] if native.available() else ["torch"]
    cpu = (native.cpu_key().splitlines() or ["?"])[0].split(":", 1)[-1].strip()
    if native.available():
        isa_flags = " ".join(f for f in native.build_flags() if f.startswith(("-m", "-D")))
        build = f"native kernels: {native.isa()} ({isa_flags})"
    else:
        build = f"native kernels unavailable ({native.disabled_reason()})"
    print(f"# {W}x{H}, D={args.depth} ({planes} planes swept per run), {args.views} views, {args.threads} "
          f"thread(s), {cpu}, torch {torch.__version__}, {build}, load {os.getloadavg()[0]:.1f}")

    def floor_rate() -> float:
        rate = max(c for name, (_, c) in conv_throughput(args.threads).items() if name.endswith("CL"))
        torch.set_num_threads(args.threads)
        return rate

    rates = [floor_rate()]
    runs: dict[str, list[dict]] = {n: [] for n in names}
    for n in names:  # warm-up (oneDNN primitives, the kernels' build)
        infer(model, images, K, E, depths, backend=n, max_planes=4, direction="forward")
    for _ in range(args.repeats):
        for n in names:
            tm: dict[str, float] = {}
            infer(model, images, K, E, depths, backend=n, max_planes=planes, timings=tm, direction="forward")
            runs[n].append(tm)
    rates.append(floor_rate())
    gflop = regularizer_flops(model, H // 4, W // 4)[0] / 1e9
    floor = gflop / statistics.mean(rates)
    print(f"conv floor: {gflop:.2f} GFLOP per plane (the regularizer's direct convolutions) at "
          f"{statistics.mean(rates):.1f} GFLOP/CPU-s (best channels-last rate, {rates[0]:.1f} before and "
          f"{rates[1]:.1f} after) = {floor:.4f} CPU s per plane\n")
    print("| backend | sweep CPU s / plane (median) | each run | wall s / plane (median) | features CPU s (median) "
          "| / floor |")
    print("|---|---:|---|---:|---:|---:|")
    for n in names:
        per = [r["sweep_cpu_s"] / planes for r in runs[n]]
        wall = statistics.median(r["sweep_s"] / planes for r in runs[n])
        feat = statistics.median(r["features_cpu_s"] for r in runs[n])
        med = statistics.median(per)
        print(f"| {n} | {med:.4f} | {', '.join(f'{p:.4f}' for p in per)} | {wall:.4f} | {feat:.2f} | "
              f"{med / floor:.2f} |")
    t0 = time.perf_counter()
    pick = choose_backend(model, "cpu", torch.float32, "auto")
    probe = measure_backends(model) if native.available() else {}
    print(f"\nauto picks: {pick} ({time.perf_counter() - t0:.1f} s to measure or read {backend_cache_path()}); "
          "the probe again now: " + ", ".join(f"{k} {1e3 * v:.1f} ms/plane" for k, v in probe.items()))
    print(f"load average at the end {os.getloadavg()[0]:.1f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
