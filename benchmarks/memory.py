"""Peak memory and time per view of R-MVSNet inference versus the number of depth planes D.

Every configuration runs in a FRESH Python subprocess, which reports its peak resident set size
(``VmHWM`` from /proc/self/status; ``ru_maxrss`` where /proc is missing), the RSS before inference
(interpreter, torch, model and inputs: "base") and the wall-clock and CPU seconds one reference view
takes (``N`` views in, one depth map out; CPU seconds are the fairer speed measure on a shared
machine). Paths compared:

* ``stream``: the ConvGRU regularizer swept plane by plane by the depth engine (:func:`rmvsnet.inference.infer`),
  O(h·w) state;
* ``full``:   the same network, full cost volume then the GRU (``infer(streaming=False)``), memory ∝ D;
* ``cnn3d``:  MVSNet's 3D U-Net on the full volume, memory ∝ D;
* ``window``: the same U-Net on sliding windows of 64 planes (stride ``--window-stride``), streamed by the
  depth engine (``cnn3d-window``), memory ∝ the window.

Mem-Util = (H/4 · W/4 · D) / peak MB, as the R-MVSNet paper defines it (cost-volume voxels per MB).
A path whose estimated peak (from the last measured D of that path and size, or the volume size
for the first one) exceeds ``--budget-gb`` is skipped and printed as "OOM/skipped". Random weights
(memory and time do not depend on them); CPU unless ``--device`` says otherwise.

Usage::

    python benchmarks/memory.py --quick
    python benchmarks/memory.py --sizes 640x512 --depths 64,128,256,512,1024 --threads 1
    python benchmarks/memory.py --sizes 1600x1200 --depths 256,512 --paths stream
"""

from __future__ import annotations

import argparse
import json
import math
import os
import resource
import subprocess
import sys
import time

PATHS = ("stream", "full", "cnn3d", "window")
DEFAULT_CONFIGS = {(640, 512): (64, 128, 256, 512, 1024), (1600, 1200): (256, 512)}
QUICK_CONFIGS = {(160, 128): (16, 32, 64, 128)}
FEATURE_CHANNELS = 32
BYTES_PER_FLOAT = 4
#: first-guess peak of a full-volume path, in cost volumes (volume + first conv output + temporaries)
VOLUME_PEAK_FACTOR = 2.5


def peak_rss_mb() -> float:
    """Peak resident set size of this process in MB (VmHWM; ru_maxrss as a fallback)."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) / 1024
    except OSError:
        pass
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def rss_mb() -> float:
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) / 1024
    except OSError:
        pass
    return float("nan")


def synthetic_rig(num_views: int, width: int, height: int, depth_min: float = 425.0, depth_max: float = 935.0):
    """Random images and a DTU-like rig: (images (1,N,3,H,W), K (1,N,3,3), E (1,N,4,4)) float32."""
    import torch

    g = torch.Generator().manual_seed(0)
    images = torch.rand(1, num_views, 3, height, width, generator=g)
    f = 1.8 * width
    K = torch.tensor([[f, 0, (width - 1) / 2], [0, f, (height - 1) / 2], [0, 0, 1.0]]).expand(1, num_views, 3, 3)
    E = torch.eye(4).repeat(1, num_views, 1, 1)
    baseline = 0.1 * (depth_min + depth_max) / 2
    for v in range(1, num_views):
        a = 2 * math.pi * v / (num_views - 1)
        E[0, v, 0, 3] = baseline * math.cos(a)
        E[0, v, 1, 3] = baseline * math.sin(a)
    return images, K.contiguous(), E


def child(cfg: dict) -> dict:
    """Run one configuration in this (fresh) process and return its measurements."""
    import torch

    torch.set_num_threads(cfg["threads"])
    from rmvsnet.geometry import depth_hypotheses
    from rmvsnet.models import RMVSNet

    device = torch.device(cfg["device"])
    torch.manual_seed(0)
    regularizer = {"cnn3d": "cnn3d", "window": "cnn3d-window"}.get(cfg["path"], "gru")
    model = RMVSNet(regularizer=regularizer, cnn3d_stride=cfg.get("window_stride", 32)).eval().to(device)
    images, K, E = (x.to(device) for x in synthetic_rig(cfg["views"], cfg["width"], cfg["height"]))
    depths = depth_hypotheses(425.0, 935.0, cfg["depth"]).float().to(device)
    base = rss_mb()
    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats(device)
    t0, c0 = time.perf_counter(), time.process_time()
    if cfg["path"] in ("stream", "window"):  # the depth engine, as rmvsnet depth runs it (backend: auto, or --backend)
        from rmvsnet.inference import infer

        out = infer(model, images, K, E, depths, chunk=cfg["chunk"], backend=cfg.get("backend", "auto"))
    else:  # the full-volume baseline (cnn3d, or the GRU after the whole volume): the model's own infer
        out = model.infer(images, K, E, depths, chunk=cfg["chunk"], streaming=False)
    if device.type == "cuda":
        torch.cuda.synchronize(device)
    seconds, cpu_seconds = time.perf_counter() - t0, time.process_time() - c0
    result = {
        "peak_mb": peak_rss_mb(),
        "base_mb": base,
        "seconds": seconds,
        "cpu_seconds": cpu_seconds,
        "mean_prob": float(out["prob"].mean()),
    }
    if device.type == "cuda":
        result["gpu_peak_mb"] = torch.cuda.max_memory_allocated(device) / 2**20
    return result


def run_config(cfg: dict, timeout: float | None) -> dict:
    """Launch a fresh interpreter for ``cfg``; returns its measurements or an ``error``."""
    cmd = [sys.executable, os.path.abspath(__file__), "--child", json.dumps(cfg)]
    env = dict(os.environ, OMP_NUM_THREADS=str(cfg["threads"]), MKL_NUM_THREADS=str(cfg["threads"]))
    try:
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, env=env)
    except subprocess.TimeoutExpired:
        return {"error": "timeout"}
    if proc.returncode != 0:
        tail = (proc.stderr.strip().splitlines() or ["?"])[-1]
        return {"error": f"rc {proc.returncode}: {tail[:60]}"}
    return json.loads(proc.stdout.strip().splitlines()[-1])


def volume_gb(width: int, height: int, depth: int) -> float:
    return FEATURE_CHANNELS * (width // 4) * (height // 4) * depth * BYTES_PER_FLOAT / 1e9


def parse_sizes(text: str) -> list[tuple[int, int]]:
    sizes = []
    for item in text.split(","):
        w, h = item.lower().split("x")
        sizes.append((int(w), int(h)))
    return sizes


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--sizes", help="comma-separated WxH (default 640x512 and 1600x1200)")
    ap.add_argument("--depths", help="comma-separated D values (default per size, see the docstring)")
    ap.add_argument("--paths", default=",".join(PATHS), help=f"subset of {','.join(PATHS)}")
    ap.add_argument("--quick", action="store_true", help="a small run (160x128, D=16..128)")
    ap.add_argument("--views", type=int, default=5)
    ap.add_argument("--chunk", type=int, default=1, help="planes warped per streaming step")
    ap.add_argument("--window-stride", type=int, default=32, help="planes between the window path's sub-volumes")
    ap.add_argument("--threads", type=int, default=1, help="torch intra-op threads in each child")
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--budget-gb", type=float, default=12.0, help="skip full-volume runs estimated above this")
    ap.add_argument("--timeout", type=float, default=None, help="seconds per configuration")
    ap.add_argument("--json", help="also write the rows to this JSON file")
    ap.add_argument("--child", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.child:
        print(json.dumps(child(json.loads(args.child))))
        return 0

    if args.quick:
        configs = dict(QUICK_CONFIGS)
    else:
        configs = dict(DEFAULT_CONFIGS)
    if args.sizes:
        sizes = parse_sizes(args.sizes)
        configs = {s: configs.get(s, DEFAULT_CONFIGS.get(s, (64, 128))) for s in sizes}
    if args.depths:
        depths = tuple(int(d) for d in args.depths.split(","))
        configs = {s: depths for s in configs}
    paths = [p for p in args.paths.split(",") if p]
    for p in paths:
        if p not in PATHS:
            ap.error(f"unknown path {p!r}; choose from {PATHS}")

    print(f"# R-MVSNet inference memory: {args.views} views, device {args.device}, {args.threads} thread(s) per "
          f"run, streaming chunk {args.chunk}, fresh process per row; peak = VmHWM (includes ~the interpreter "
          f"and torch), Mem-Util = (H/4*W/4*D)/peak MB; budget {args.budget_gb:g} GB")
    header = (f"{'size':>10} {'D':>5} {'path':>7} {'peak MB':>9} {'base MB':>8} {'s/view':>8} {'cpu s':>8} "
              f"{'Mem-Util':>9}")
    print(header)
    print("-" * len(header))
    rows = []
    for (W, H), depths in configs.items():
        last: dict[str, tuple[int, float, float]] = {}  # path -> (D, peak, base) of the last measured run
        for D in sorted(depths):
            for path in paths:
                estimate = None
                if path not in ("stream", "window"):
                    if path in last:
                        d0, p0, b0 = last[path]
                        estimate = (b0 + (p0 - b0) * D / d0) / 1e3
                    else:
                        estimate = VOLUME_PEAK_FACTOR * volume_gb(W, H, D)
                row = {"width": W, "height": H, "depth": D, "path": path}
                if estimate is not None and estimate > args.budget_gb:
                    row["error"] = f"OOM/skipped (est. {estimate:.1f} GB)"
                else:
                    cfg = dict(path=path, width=W, height=H, depth=D, views=args.views, chunk=args.chunk,
                               threads=args.threads, device=args.device, window_stride=args.window_stride)
                    row.update(run_config(cfg, args.timeout))
                    if "error" not in row:
                        last[path] = (D, row["peak_mb"], row["base_mb"])
                        row["mem_util"] = (W // 4) * (H // 4) * D / row["peak_mb"]
                rows.append(row)
                if "error" in row:
                    print(f"{W}x{H:<5} {D:>5} {path:>7} {row['error']}", flush=True)
                else:
                    print(f"{W}x{H:<5} {D:>5} {path:>7} {row['peak_mb']:9.0f} {row['base_mb']:8.0f} "
                          f"{row['seconds']:8.2f} {row['cpu_seconds']:8.2f} {row['mem_util']:9.0f}", flush=True)
    summarize(rows)
    if args.json:
        with open(args.json + ".tmp", "w") as f:
            json.dump(rows, f, indent=1)
        os.replace(args.json + ".tmp", args.json)
    return 0


def summarize(rows: list[dict]) -> None:
    """Print the checks the benchmark exists for."""
    ok = [r for r in rows if "error" not in r]
    print()
    for W, H in sorted({(r["width"], r["height"]) for r in ok}):
        at = {(r["path"], r["depth"]): r for r in ok if (r["width"], r["height"]) == (W, H)}
        stream_d = sorted(d for p, d in at if p == "stream")
        if len(stream_d) >= 2:
            lo, hi = at[("stream", stream_d[0])], at[("stream", stream_d[-1])]
            print(f"{W}x{H}: streaming peak at D={stream_d[-1]} / D={stream_d[0]}: "
                  f"{hi['peak_mb'] / lo['peak_mb']:.3f}x (target <= 1.1)")
        window_d = sorted(d for p, d in at if p == "window")
        if len(window_d) >= 2:
            lo, hi = at[("window", window_d[0])], at[("window", window_d[-1])]
            print(f"{W}x{H}: windowed 3D U-Net peak at D={window_d[-1]} / D={window_d[0]}: "
                  f"{hi['peak_mb'] / lo['peak_mb']:.3f}x")
        cnn_d = sorted(d for p, d in at if p == "cnn3d")
        if cnn_d and ("stream", cnn_d[-1]) in at:
            d = cnn_d[-1]
            ratio = at[("stream", d)]["mem_util"] / at[("cnn3d", d)]["mem_util"]
            print(f"{W}x{H}: Mem-Util streaming / cnn3d at D={d} (largest cnn3d that ran): {ratio:.1f}x (target >= 10)")
        for d in sorted(d for p, d in at if p == "full"):
            if ("stream", d) in at:
                s, f = at[("stream", d)]["cpu_seconds"], at[("full", d)]["cpu_seconds"]
                sw, fw = at[("stream", d)]["seconds"], at[("full", d)]["seconds"]
                print(f"{W}x{H}: D={d} CPU time streaming {s:.2f} s vs full-volume {f:.2f} s: {s / f:.2f}x "
                      f"(target <= 1.3); wall {sw:.2f} vs {fw:.2f} s")


if __name__ == "__main__":
    sys.exit(main())
