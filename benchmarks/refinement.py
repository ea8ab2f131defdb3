"""Seconds per view of the variational depth refinement (paper §4.2: 6.2 s/view on a GTX 1080 Ti), and
(``--accuracy``) its effect on the shipped GRU's depth maps on held-out generated scenes.

A reference view and 4 source views of a textured slanted plane (rendered analytically at the
depth-map size), a depth map half a plane step off, 20 iterations, float32, all torch threads (or
``--threads``). Prints a Markdown table of wall-clock and process CPU seconds (on a shared machine
the wall time includes waiting for the cores); a one-iteration warm-up per size is not timed.

    .venv/bin/python benchmarks/refinement.py [--sizes 160x128 320x256 800x600] [--repeats 2]

With ``--accuracy``: the shipped GRU (``load_pretrained("gru")``) through
:func:`rmvsnet.pipeline.depth.estimate_view_depth` with and without ``refine`` on generated scenes
(seeds 9100+, never used in training), every view as reference; depth MAE of the network's map
(its winner-take-all staircase) and of the refined map against the GT sampled at the depth map's
pixel centres (:func:`rmvsnet.pipeline.depth_eval.gt_at_resolution`), one Markdown row per scene.

    .venv/bin/python benchmarks/refinement.py --accuracy [--seeds 9100,9101] [--kinds ring,walk]
        [--size 160x128] [--views 6] [--num-depth 48]
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time

import numpy as np
import torch

from rmvsnet.geometry.refinement import RefinementConfig, refine_depth


def _look_at(center, target, up=(0.0, -1.0, 0.0)) -> np.ndarray:
    c = np.asarray(center, dtype=np.float64)
    z = np.asarray(target, dtype=np.float64) - c
    z /= np.linalg.norm(z)
    x = np.cross(np.asarray(up), z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    E = np.eye(4)
    E[:3, :3] = np.stack([x, y, z])
    E[:3, 3] = -E[:3, :3] @ c
    return E


def make_views(width: int, height: int, num_sources: int = 4, seed: int = 0) -> dict[str, torch.Tensor]:
    """A textured plane seen by a reference and ``num_sources`` cameras (float32 tensors, B = 1)."""
    rng = np.random.default_rng(seed)
    f = 1.2 * width
    K = np.array([[f, 0, (width - 1) / 2], [0, f, (height - 1) / 2], [0, 0, 1.0]])
    target = np.array([0.0, 0.0, 4.0])
    Es = [_look_at([0, 0, 0], target)]
    for i in range(num_sources):
        a = 2 * np.pi * i / num_sources
        Es.append(_look_at([0.4 * np.cos(a), 0.4 * np.sin(a), 0.0], target))
    n = np.array([0.3, -0.2, -1.0])
    n /= np.linalg.norm(n)
    c = n @ target
    ax = np.cross(n, [0.0, 1.0, 0.0])
    ax /= np.linalg.norm(ax)
    bx = np.cross(n, ax)
    freq = rng.normal(size=(8, 2)) * width / 40.0  # texture detail scales with the image
    phase = rng.uniform(0, 2 * np.pi, (8, 3))
    images, depth = [], None
    u, v = np.meshgrid(np.arange(width), np.arange(height))
    pix = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(K).T
    for k, E in enumerate(Es):
        R, t = E[:3, :3], E[:3, 3]
        C = -R.T @ t
        rays = pix @ R
        s = (c - n @ C) / (rays @ n)
        X = C + s[..., None] * rays
        st = np.stack([X @ ax, X @ bx], -1)
        images.append((0.5 + 0.2 * np.sin(2 * np.pi * (st @ freq.T)[..., None] + phase).sum(-2) / 2).clip(0, 1))
        if k == 0:
            depth = s
    T = lambda a: torch.from_numpy(np.ascontiguousarray(a)).float()  # noqa: E731
    img = torch.stack([T(im).permute(2, 0, 1) for im in images])[None]
    return dict(ref=img[:, 0], src=img[:, 1:], depth=T(depth)[None], K=T(K)[None],
                E=T(Es[0])[None], Ks=T(K)[None, None].repeat(1, num_sources, 1, 1),
                Es=torch.stack([T(E) for E in Es[1:]])[None])


def time_refinement(width: int, height: int, repeats: int, iterations: int = 20) -> tuple[float, float]:
    """(wall seconds, process CPU seconds over all threads) of the fastest of ``repeats`` runs."""
    v = make_views(width, height)
    step = 0.02  # relative depth of one plane step
    init = v["depth"] * (1 + 0.5 * step)
    args = (init, v["ref"], v["src"], v["K"], v["E"], v["Ks"], v["Es"], step * init)
    cfg = RefinementConfig(iterations=iterations)
    refine_depth(*args, config=RefinementConfig(iterations=1))  # warm-up
    times = []
    for _ in range(repeats):
        t, c = time.perf_counter(), time.process_time()
        refine_depth(*args, config=cfg)
        times.append((time.perf_counter() - t, time.process_time() - c))
    return min(times)


def accuracy_rows(seeds: list[int], kinds: list[str], size: tuple[int, int], views: int, num_depth: int,
                  scenes_dir: str) -> list[dict]:
    """Per scene: depth MAE of the GRU's map and of its refinement, over the views' valid GT pixels."""
    from rmvsnet.data.scene import Scene
    from rmvsnet.data.synthetic import generate_scene
    from rmvsnet.pipeline.depth import DepthOptions, estimate_view_depth
    from rmvsnet.pipeline.depth_eval import gt_at_resolution
    from rmvsnet.weights import load_pretrained

    model = load_pretrained("gru")
    opts = DepthOptions(num_views=views, num_depth=num_depth, refine=True)  # num_views counts the reference
    W, H = size
    rows = []
    for kind in kinds:
        for seed in seeds:
            root = os.path.join(scenes_dir, f"{kind}_{seed}_{W}x{H}_v{views}")
            if not os.path.exists(os.path.join(root, "pair.txt")):
                generate_scene(root, seed=seed, num_views=views, size=(W, H), kind=kind, num_depth=num_depth)
            scene = Scene.from_folder(root)
            err0, err1, seconds, worse = [], [], 0.0, 0
            for v in scene.ids:
                t = time.perf_counter()
                vd = estimate_view_depth(scene, v, model, opts)  # one network run gives both maps
                seconds += time.perf_counter() - t
                gt = gt_at_resolution(scene.load_view(v, num_depth=num_depth).depth, vd.depth.shape)
                ok = (gt > 0) & np.isfinite(gt) & (vd.depth > 0) & (vd.refined > 0)
                e0, e1 = np.abs(vd.depth - gt)[ok], np.abs(vd.refined - gt)[ok]
                err0.append(e0)
                err1.append(e1)
                worse += int(e1.mean() > e0.mean())
            e0, e1 = np.concatenate(err0), np.concatenate(err1)
            rows.append(dict(scene=f"{kind} {seed}", views=len(scene.ids), pixels=e0.size, mae0=float(e0.mean()),
                             mae1=float(e1.mean()), med0=float(np.median(e0)), med1=float(np.median(e1)),
                             worse=worse, seconds=seconds / len(scene.ids)))
    return rows


def print_accuracy(rows: list[dict], size: tuple[int, int], views: int, num_depth: int) -> None:
    W, H = size
    print(f"shipped GRU, {W}×{H} images, {views} views (all as reference, {views - 1} sources each), D={num_depth} "
          f"inverse depth; depth maps at {W // 4}×{H // 4}, refined at that size (upsample 1)")
    print()
    print("| scene | pixels | MAE network | MAE refined | change | median network | median refined "
          "| views worse | s / view (net + refine) |")
    print("|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        change = 100 * (r["mae1"] / r["mae0"] - 1)
        print(f"| {r['scene']} | {r['pixels']} | {r['mae0']:.4f} | {r['mae1']:.4f} | {change:+.1f} % | "
              f"{r['med0']:.4f} | {r['med1']:.4f} | {r['worse']}/{r['views']} | {r['seconds']:.2f} |")
    mean = np.mean([100 * (r["mae1"] / r["mae0"] - 1) for r in rows])
    print(f"\nmean change of the MAE: {mean:+.1f} %")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--sizes", nargs="+", default=["160x128", "320x256", "800x600"], help="depth-map sizes WxH")
    p.add_argument("--repeats", type=int, default=2, help="timed runs per size (the minimum is reported)")
    p.add_argument("--threads", type=int, default=0, help="torch threads (0: all cores)")
    p.add_argument("--accuracy", action="store_true", help="MAE of the GRU's depth with and without refinement")
    p.add_argument("--seeds", default="9100,9101", help="--accuracy: scene seeds (9100+ are held out)")
    p.add_argument("--kinds", default="ring,walk", help="--accuracy: scene kinds")
    p.add_argument("--size", default="160x128", help="--accuracy: image size WxH")
    p.add_argument("--views", type=int, default=6, help="--accuracy: views per scene")
    p.add_argument("--num-depth", type=int, default=48, help="--accuracy: depth planes D")
    p.add_argument("--scenes-dir", default=os.path.join(tempfile.gettempdir(), "rmvsnet_refinement_scenes"))
    a = p.parse_args(argv)
    torch.set_num_threads(a.threads or os.cpu_count() or 1)
    if a.accuracy:
        size = tuple(int(x) for x in a.size.lower().split("x"))
        rows = accuracy_rows([int(s) for s in a.seeds.split(",")], a.kinds.split(","), size, a.views, a.num_depth,
                             a.scenes_dir)
        print_accuracy(rows, size, a.views, a.num_depth)
        return 0
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, {os.cpu_count()} cores, "
          f"load average {load:.1f} at start; 4 source views, 20 iterations, float32")
    print()
    print("| depth map | s / view (wall) | CPU s / view (all threads) |")
    print("|---|---|---|")
    for size in a.sizes:
        w, h = (int(x) for x in size.lower().split("x"))
        wall, cpu = time_refinement(w, h, a.repeats)
        print(f"| {w}×{h} | {wall:.2f} | {cpu:.2f} |", flush=True)
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(f"\nload average {load:.1f} at the end (paper: 6.2 s/view on a GTX 1080 Ti)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
