"""Any image size in bounded memory: tiled streaming inference at scale, and the overlap it needs.

Rows (``--rows``): each configuration runs :func:`rmvsnet.inference.infer` in a FRESH
Python subprocess (random weights, random images, a DTU-like 5-view rig; float32, CPU) and reports
its peak resident set size (``VmHWM``), the RSS of the interpreter + torch + model before the inputs
exist ("base"), the tile the memory budget chose, the memory model's estimate
(:func:`rmvsnet.inference.estimate_memory_bytes`; compare it with peak − base) and the wall and
CPU seconds. A run that would take too long on this CPU is cut after ``P`` planes of the sweep
(``--max-planes P1,P2``): the time per view is then extrapolated linearly in D, ``t(D) = t_features +
D · t_sweep(P) / P`` (the stages are timed separately, in process CPU seconds, which a shared machine
does not inflate), and the peaks of the two runs show that memory does not depend on the planes swept.
``--estimate`` first prints the predicted CPU time per view from the FLOP count and this machine's
conv throughput (``benchmarks/flops.py``).

Decay (``--decay``): how far the influence of a cost reaches through the ConvGRU, measured two ways
on one generated ring scene (``--scene`` or a fresh one): (a) impulse: perturb the reference
features at one pixel and report the largest change of the log-sum-exp and probability at each
Chebyshev distance r; (b) crops: sweep a central 32×32 (feature px) tile with overlap o and compare
its centre with the untiled sweep (fraction of identical argmax, max and 99th percentile |Δprob|).
Random weights at gain 1 (PyTorch's init) and scaled by ``--gains`` (a stronger recurrence, a
stress test); ``--weights`` adds a trained checkpoint.

Usage::

    python benchmarks/scale.py --estimate --rows 1600x1200:256,6000x4000:256
    python benchmarks/scale.py --rows 1600x1200:256 --budget-gb 12
    python benchmarks/scale.py --rows 6000x4000:256 --budget-gb 12 --max-planes 2,4
    python benchmarks/scale.py --rows 1600x1200:256 --tiles 128,256,512 --max-planes 2   # memory model check
    python benchmarks/scale.py --decay --size 640x512 --depth 256 --gains 1,4
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from memory import peak_rss_mb, rss_mb, synthetic_rig  # noqa: E402

#: The paper's Table 2 sizes (R-MVSNet, CVPR 2019): DTU 1600×1200 at D = 256 and 512, Tanks and Temples
#: 1920×1056 at D ≈ 900, ETH3D 928×480 at D ≈ 350 (``--rows paper``).
PAPER_ROWS = "1600x1200:256,1600x1200:512,1920x1056:900,928x480:350"
CROP_TILE = 32  # feature pixels of the central tile in the decay measurement
DECAY_OVERLAPS = (0, 4, 8, 16, 24, 32, 48)
DECAY_RADII = (0, 1, 2, 4, 8, 12, 16, 24, 32, 48)


# ---------------------------------------------------------------------------------------------- rows
def child(cfg: dict) -> dict:
    import torch

    torch.set_num_threads(cfg["threads"])
    from rmvsnet.geometry import depth_hypotheses
    from rmvsnet.inference import choose_backend, choose_tile, estimate_memory_bytes, infer
    from rmvsnet.models import RMVSNet

    torch.manual_seed(0)
    model = RMVSNet().eval()
    base = rss_mb()
    W, H, N, D = cfg["width"], cfg["height"], cfg["views"], cfg["depth"]
    images, K, E = synthetic_rig(N, W, H)
    depths = depth_hypotheses(425.0, 935.0, D).float()
    tile = cfg.get("tile")
    backend = cfg.get("backend", "auto")
    chosen = choose_backend(model, images.device, images.dtype, backend)  # as rmvsnet depth chooses
    native = chosen == "native"
    if tile is None and cfg.get("budget_gb") is not None:
        tile = choose_tile(H, W, N, D, cfg["chunk"], cfg["budget_gb"], native=native,
                           both=cfg.get("direction", "both") == "both")
    t0, c0 = time.perf_counter(), time.process_time()
    timings: dict[str, float] = {}
    out = infer(model, images, K, E, depths, tile=tile, chunk=cfg["chunk"], max_planes=cfg.get("max_planes"),
                backend=backend, timings=timings, direction=cfg.get("direction", "both"))
    seconds, cpu = time.perf_counter() - t0, time.process_time() - c0
    return {
        "peak_mb": peak_rss_mb(), "base_mb": base, "seconds": seconds, "cpu_seconds": cpu, "tile": tile,
        "estimate_mb": estimate_memory_bytes(H, W, N, D, cfg["chunk"], tile, native=native,
                                             both=cfg.get("direction", "both") == "both") / 2**20,
        "mean_prob": float(out["prob"].mean()), "load": os.getloadavg()[0], "backend": chosen, **timings,
    }


def run_child(cfg: dict, timeout: float | None) -> dict:
    cmd = [sys.executable, os.path.abspath(__file__), "--child", json.dumps(cfg)]
    env = dict(os.environ, OMP_NUM_THREADS=str(cfg["threads"]), MKL_NUM_THREADS=str(cfg["threads"]))
    try:
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, env=env)
    except subprocess.TimeoutExpired:
        return {"error": "timeout"}
    if proc.returncode != 0:
        tail = (proc.stderr.strip().splitlines() or ["?"])[-1]
        return {"error": f"rc {proc.returncode}: {tail[:80]}"}
    return json.loads(proc.stdout.strip().splitlines()[-1])


def estimate_rows(rows: list[tuple[int, int, int]], views: int, threads: int) -> None:
    """Predicted CPU seconds per view = convolution FLOPs / sustained conv throughput (the floor)."""
    import torch
    from flops import conv_throughput, feature_flops, regularizer_flops

    from rmvsnet.models import RMVSNet

    model = RMVSNet().eval()
    rate = max(cpu for _, cpu in conv_throughput(threads).values())
    torch.set_num_threads(threads)
    print(f"# Floor estimate: conv FLOPs / {rate:.1f} GFLOP per CPU second (best 3x3 conv rate, {threads} "
          f"thread(s), load {os.getloadavg()[0]:.2f}); CPU seconds")
    print("| size | D | features GFLOP (N views) | GFLOP / plane | floor s / plane | floor s / view |")
    print("|---|---:|---:|---:|---:|---:|")
    for W, H, D in rows:
        ff = views * feature_flops(model, H, W)
        fr, _ = regularizer_flops(model, H // 4, W // 4)
        print(f"| {W}x{H} | {D} | {ff / 1e9:.0f} | {fr / 1e9:.1f} | {fr / rate / 1e9:.2f} | "
              f"{(ff + D * fr) / rate / 1e9:.0f} |")
    print()


def measure_rows(args: argparse.Namespace, rows: list[tuple[int, int, int]]) -> None:
    planes = [int(p) for p in args.max_planes.split(",")] if args.max_planes else [None]
    tiles = [int(t) for t in args.tiles.split(",")] if args.tiles else [None]
    print(f"# Tiled streaming inference: N={args.views}, chunk {args.chunk}, {args.threads} thread(s), budget "
          f"{args.budget_gb} GB (when no tile is given), fresh process per row, random weights")
    print("| size | D | backend | planes swept | tile (px) | tiles | peak MB | base MB | peak - base MB | model MB "
          "| wall s | CPU s | features CPU s | sweep CPU s / plane | CPU s / view at D (extrapolated) | load |")
    print("|---|---:|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    results = []
    for W, H, D in rows:
        for tile in tiles:
            measured = []
            for p in planes:
                cfg = dict(width=W, height=H, depth=D, views=args.views, chunk=args.chunk, threads=args.threads,
                           budget_gb=args.budget_gb, tile=tile, max_planes=p, backend=args.backend,
                           direction=args.direction)
                r = {**cfg, **run_child(cfg, args.timeout)}  # the child's tile (budget's choice) wins
                results.append(r)
                if "error" in r:
                    print(f"| {W}x{H} | {D} | {args.backend} | {p or D} | {tile or '-'} | {r['error']} |", flush=True)
                    continue
                measured.append(r)
                swept = p or D
                per_plane = r["sweep_cpu_s"] / swept
                print(f"| {W}x{H} | {D} | {r['backend']} | {swept} | {r['tile'] or 'one'} | {r['tiles']} | "
                      f"{r['peak_mb']:.0f} | {r['base_mb']:.0f} | {r['peak_mb'] - r['base_mb']:.0f} | "
                      f"{r['estimate_mb']:.0f} | "
                      f"{r['seconds']:.0f} | {r['cpu_seconds']:.0f} | {r['features_cpu_s']:.0f} | {per_plane:.2f} | "
                      f"{r['features_cpu_s'] + D * per_plane:.0f}{'' if swept == D else ' (extrap.)'} | "
                      f"{r['load']:.1f} |", flush=True)
            if len(measured) == 2 and measured[0]["max_planes"] and measured[1]["max_planes"]:
                a, b = measured
                slope = (b["sweep_cpu_s"] - a["sweep_cpu_s"]) / (b["max_planes"] - a["max_planes"])
                full = b["features_cpu_s"] + b["sweep_cpu_s"] + slope * (D - b["max_planes"])
                print(f"  {W}x{H} tile {a['tile'] or 'one'}: sweep CPU s from P={a['max_planes']} to "
                      f"P={b['max_planes']}: {slope:.2f} per plane -> {full:.0f} CPU s per view at D={D}; peak "
                      f"{a['peak_mb']:.0f} MB at P={a['max_planes']} vs {b['peak_mb']:.0f} MB at "
                      f"P={b['max_planes']} (memory does not grow with the planes swept)", flush=True)
    if args.json:
        with open(args.json + ".tmp", "w") as f:
            json.dump(results, f, indent=1)
        os.replace(args.json + ".tmp", args.json)


# ---------------------------------------------------------------------------------------------- decay
def load_scene_views(scene_dir: str, ref: int, num_views: int):
    import numpy as np
    import torch

    from rmvsnet.data.scene import Scene

    scene = Scene.from_folder(scene_dir)
    ids = [ref] + scene.source_ids(ref, num_views)
    views = [scene.load_view(v, with_depth=False) for v in ids]
    images = torch.from_numpy(np.stack([v.image for v in views])).permute(0, 3, 1, 2)[None].float()
    K = torch.from_numpy(np.stack([v.K for v in views]))[None].float()
    E = torch.from_numpy(np.stack([v.E for v in views]))[None].float()
    return images, K, E, views[0].depth_min, views[0].depth_max


def decay(args: argparse.Namespace) -> None:
    import torch

    from rmvsnet.geometry import depth_hypotheses, intrinsics_scale
    from rmvsnet.inference import choose_backend, make_backend, sweep_features
    from rmvsnet.models import RMVSNet

    torch.set_num_threads(args.threads)
    W, H = (int(x) for x in args.size.lower().split("x"))
    scene = args.scene
    if scene is None:
        from rmvsnet.data.synthetic import generate_scene

        scene = str(Path(args.work) / f"ring_{W}x{H}")
        if not (Path(scene) / "pair.txt").exists():
            generate_scene(scene, seed=0, num_views=args.views, size=(W, H), kind="ring", num_depth=args.depth)
    images, K, E, dmin, dmax = load_scene_views(scene, 0, args.views)
    depths = depth_hypotheses(dmin, dmax, args.depth, inverse=True).float()[0]
    models = [(f"random x{g:g}", None, g) for g in (float(x) for x in args.gains.split(","))]
    if args.weights:
        models.append((f"weights {Path(args.weights).name}", args.weights, 1.0))
    print(f"# Influence decay through the ConvGRU: {W}x{H} ring scene, N={args.views}, D={args.depth}, "
          f"chunk 4, float32, {args.threads} thread(s), load {os.getloadavg()[0]:.2f}")
    for name, weights, gain in models:
        torch.manual_seed(0)
        model = RMVSNet().eval()
        if weights:
            from rmvsnet.weights import load_state_into

            load_state_into(model, weights, "gru")
        with torch.no_grad():
            for p in model.regularizer.parameters():
                p.mul_(gain)
            backend = make_backend(choose_backend(model, "cpu", images.dtype))
            feats = backend.features(model, images, None)[0]
            K_feat = intrinsics_scale(K[0], 0.25)
            h, w = feats.shape[-2:]
            t0 = time.process_time()
            best, idx, lse, _ = sweep_features(model, feats, K_feat, E[0], depths, backend)
            prob = torch.exp(best - lse)
            t_full = time.process_time() - t0
            cy, cx = h // 2, w // 2
            f2 = feats.clone()
            f2[0, :, cy, cx] += 3 * feats[0].std()
            b2, i2, l2, _ = sweep_features(model, f2, K_feat, E[0], depths, backend)
            p2 = torch.exp(b2 - l2)
            yy, xx = torch.meshgrid(torch.arange(h), torch.arange(w), indexing="ij")
            r = torch.maximum((yy - cy).abs(), (xx - cx).abs())
            print(f"\n## {name} (untiled sweep {t_full:.0f} CPU s; mean prob {prob.mean():.3f}, "
                  f"1/D = {1 / args.depth:.4f})")
            print("| impulse distance r (feature px) | max abs(d lse) | max abs(d prob) | argmax changed |")
            print("|---:|---:|---:|---:|")
            for R in DECAY_RADII:
                sel = r == R
                if not bool(sel.any()):
                    continue
                print(f"| {R} | {(l2 - lse).abs()[sel].max():.1e} | {(p2 - prob).abs()[sel].max():.1e} | "
                      f"{(i2 != idx)[sel].double().mean():.3f} |")
            print("| overlap o (feature px / image px) | identical argmax | max abs(d prob) | p99 abs(d prob) |")
            print("|---:|---:|---:|---:|")
            T = CROP_TILE
            y0, x0 = cy - T // 2, cx - T // 2
            for o in DECAY_OVERLAPS:
                crop = (max(0, y0 - o), min(h, y0 + T + o), max(0, x0 - o), min(w, x0 + T + o))
                bc, ic, lc, _ = sweep_features(model, feats, K_feat, E[0], depths, backend, crop=crop)
                ky, kx = y0 - crop[0], x0 - crop[2]
                pc = torch.exp(bc - lc)[ky : ky + T, kx : kx + T]
                ic = ic[ky : ky + T, kx : kx + T]
                dp = (pc - prob[y0 : y0 + T, x0 : x0 + T]).abs().flatten()
                same = (ic == idx[y0 : y0 + T, x0 : x0 + T]).double().mean()
                print(f"| {o} / {4 * o} | {same:.4f} | {dp.max():.1e} | {dp.quantile(0.99):.1e} |", flush=True)
    print(f"\nload average at the end {os.getloadavg()[0]:.2f}")


# ---------------------------------------------------------------------------------------------- main
def parse_rows(text: str) -> list[tuple[int, int, int]]:
    rows = []
    for item in text.replace("paper", PAPER_ROWS).split(","):
        size, _, d = item.partition(":")
        w, h = size.lower().split("x")
        rows.append((int(w), int(h), int(d or 256)))
    return rows


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--rows", default="1600x1200:256,6000x4000:256",
                    help="WxH:D,... ('paper': the paper's Table 2 sizes)")
    ap.add_argument("--backend", default="auto", choices=["auto", "torch", "native"])
    ap.add_argument("--direction", default="both", choices=["both", "forward"],
                    help="the sweep (default both, rmvsnet depth's; forward: one sweep, as before the tenth session)")
    ap.add_argument("--views", type=int, default=5)
    ap.add_argument("--chunk", type=int, default=4)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--budget-gb", type=float, default=12.0)
    ap.add_argument("--tiles", help="comma-separated tile sizes (px) instead of the budget's choice")
    ap.add_argument("--max-planes", help="P or P1,P2: sweep only P planes (time extrapolated from two)")
    ap.add_argument("--timeout", type=float, default=None, help="seconds per row")
    ap.add_argument("--estimate", action="store_true", help="print the FLOP/throughput estimate first")
    ap.add_argument("--estimate-only", action="store_true")
    ap.add_argument("--json", help="write the measured rows to this JSON file")
    ap.add_argument("--decay", action="store_true", help="measure the influence decay instead of rows")
    ap.add_argument("--size", default="640x512", help="decay: WxH of the generated scene")
    ap.add_argument("--depth", type=int, default=256, help="decay: D")
    ap.add_argument("--gains", default="1,4", help="decay: scale factors of the random regularizer weights")
    ap.add_argument("--weights", help="decay: a trained gru weights file or checkpoint as well")
    ap.add_argument("--scene", help="decay: an existing scene folder (view 0 is the reference)")
    ap.add_argument("--work", default="/tmp/rmvsnet_scale", help="decay: where to generate the scene")
    ap.add_argument("--child", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.child:
        print(json.dumps(child(json.loads(args.child))))
        return 0
    if args.decay:
        decay(args)
        return 0
    rows = parse_rows(args.rows)
    if args.estimate or args.estimate_only:
        estimate_rows(rows, args.views, args.threads)
    if not args.estimate_only:
        measure_rows(args, rows)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
