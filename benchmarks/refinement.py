"""The variational refinement (paper §4.2) on the network's own output, and its cost per view.

``--accuracy`` (default): generated scenes never used in training or tuning, the network's depth
(``--regularizer gru`` = the shipped weights, or ``zncc``) and the refinement at ×1 and ×2. The GT is
ray-cast at the refinement grid's own pixel centres (integer-centre convention; no nearest-sample
offset). Per view and per pixel class (from the GT: ``edge`` = within ~4 image px of a GT depth jump
> 2 % of the range, ``occluded`` = not seen by at least one source (GT visibility), then ``textured``
/ ``flat`` by the grey reference's 5×5 standard deviation > 0.03): the median error of the *near*
pixels (initial depth within 2 % of the range of the GT), before → after, as a fraction of the depth
range, and the fractions of pixels within 1 % / 0.25 % of the range; ``--bins``: the near pixels by their
initial error in plane steps, before → after. Network outputs are cached in ``--scenes-dir``
(``net_{reg}_{digest of the weights}_{ref}.npz``), so the refinement can be re-measured without the network.

    RMVSNET_NATIVE=0 python benchmarks/refinement.py --kinds ring,walk --seeds 61001,61002 --refs 0,2,4

``--speed``: seconds per view of the refinement at 1600×1200 images, ×2 upsampling of a 400×300 map,
4 sources (a textured slanted plane rendered analytically), and (``--network``) the network on a
generated 1600×1200 scene, D = 256, 5 views, in the same process, one thread.

    python benchmarks/refinement.py --speed [--network]
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time

import numpy as np
import torch
import torch.nn.functional as F

from rmvsnet.geometry import intrinsics_scale
from rmvsnet.pipeline.refine import RefinementConfig, RefinementInputs, refine

CLASSES = ("all", "flat", "textured", "edge", "occluded")


# ------------------------------------------------------------------------------------------ data
def _scene_root(scenes_dir: str, kind: str, seed: int, size: tuple[int, int], views: int, D: int) -> str:
    from rmvsnet.data.synthetic import generate_scene

    root = os.path.join(scenes_dir, f"{kind}_{seed}_{size[0]}x{size[1]}_v{views}_d{D}")
    if not os.path.exists(os.path.join(root, "pair.txt")):
        generate_scene(root, seed=seed, num_views=views, size=size, kind=kind, num_depth=D)
    return root


def _weights_digest(regularizer: str, weights: str | None) -> str:
    """First 12 hex digits of the SHA-256 of the weights file a row runs (the cache must not outlive the
    weights it was made with: a promoted file has the same name); "none" for a model without weights."""
    from rmvsnet.pipeline.provenance import file_digest
    from rmvsnet.weights import SHIPPED, shipped_path

    name = weights or regularizer
    path = shipped_path(name) if name in SHIPPED else (name if os.path.isfile(name) else None)
    return "none" if path is None else file_digest(path)[:12]


def network_case(root: str, ref: int, regularizer: str, num_depth: int, num_views: int = 5,
                 weights: str | None = None) -> dict:
    """The network's depth of view ``ref`` (cached) and the inputs the refinement needs."""
    from rmvsnet.data.scene import Scene
    from rmvsnet.pipeline.depth import DepthOptions, estimate_view_depth

    scene = Scene.from_folder(root)
    cache = os.path.join(root, f"net_{weights or regularizer}_{_weights_digest(regularizer, weights)}_{ref}.npz")
    if not os.path.exists(cache):
        from rmvsnet.cli._common import load_model

        t = time.process_time()
        vd = estimate_view_depth(scene, ref, load_model(regularizer, weights),
                                 DepthOptions(num_views=num_views, num_depth=num_depth))
        np.savez(cache, depth=vd.depth, seconds=time.process_time() - t)
    z = np.load(cache)
    ids = [ref] + scene.source_ids(ref, num_views)
    views = [scene.load_view(v, with_depth=False, num_depth=num_depth) for v in ids]
    imgs = torch.from_numpy(np.stack([v.image for v in views])).permute(0, 3, 1, 2)[None].float()
    return dict(depth=torch.from_numpy(z["depth"]).float(), imgs=imgs,
                K=torch.from_numpy(np.stack([v.K for v in views]))[None],
                E=torch.from_numpy(np.stack([v.E for v in views]))[None],
                dmin=views[0].depth_min, dmax=views[0].depth_max, D=num_depth,
                net_seconds=float(z["seconds"]) if "seconds" in z else float("nan"))


def refinement_inputs(c: dict) -> RefinementInputs:
    depth = c["depth"]
    interval = depth.double() ** 2 * (1 / c["dmin"] - 1 / c["dmax"]) / (c["D"] - 1)  # inverse-depth planes
    return RefinementInputs(c["imgs"][:, 0], c["imgs"][:, 1:], c["K"][:, 0], c["E"][:, 0], c["K"][:, 1:],
                            c["E"][:, 1:], depth[None], interval[None].float(), (depth > 0)[None])


def _raycast_depth(rc, K: np.ndarray, E: np.ndarray, w: int, h: int) -> np.ndarray:
    import open3d as o3d

    from rmvsnet.data.synthetic.render import pinhole_rays

    rays = pinhole_rays(K, E, w, h, 1).reshape(-1, 6)
    t = rc.cast_rays(o3d.core.Tensor(np.ascontiguousarray(rays)))["t_hit"].numpy().reshape(h, w)
    return np.where(np.isfinite(t), t, 0.0)


def gt_and_classes(c: dict, kind: str, seed: int, f: int) -> tuple[torch.Tensor, dict]:
    """GT z-depth on the ×f refinement grid and the pixel classes (module docstring)."""
    from rmvsnet.data.synthetic.scenes import build_scene
    from rmvsnet.geometry.reprojection import reproject_depth

    rc = build_scene(seed, kind).raycasting_scene()
    h, w = c["depth"].shape[0] * f, c["depth"].shape[1] * f
    H, W = c["imgs"].shape[-2:]
    Ks = [intrinsics_scale(c["K"][0, i], w / W, h / H) for i in range(c["K"].shape[1])]
    gts = [_raycast_depth(rc, K.numpy(), c["E"][0, i].numpy(), w, h) for i, K in enumerate(Ks)]
    g = torch.from_numpy(gts[0])
    ok = g > 0
    rng = c["dmax"] - c["dmin"]
    jx = ((g[:, 1:] - g[:, :-1]).abs() > 0.02 * rng) | (ok[:, 1:] != ok[:, :-1])
    jy = ((g[1:] - g[:-1]).abs() > 0.02 * rng) | (ok[1:] != ok[:-1])
    jump = torch.zeros_like(ok)
    jump[:, 1:] |= jx
    jump[:, :-1] |= jx
    jump[1:] |= jy
    jump[:-1] |= jy
    edge = F.max_pool2d(jump[None, None].float(), 2 * f + 1, 1, f)[0, 0] > 0
    occ = torch.zeros_like(ok)
    for i in range(1, len(Ks)):
        uv, z = reproject_depth(g[None].double(), Ks[0][None], c["E"][:, 0], Ks[i][None], c["E"][:, i])
        u, v = uv[0, ..., 0], uv[0, ..., 1]
        seen = torch.from_numpy(gts[i])[v.round().long().clamp(0, h - 1), u.round().long().clamp(0, w - 1)]
        inside = (u >= 0) & (u <= w - 1) & (v >= 0) & (v <= h - 1)
        occ |= ~inside | (seen <= 0) | (z[0] > seen + 0.01 * rng)
    grey = F.interpolate(c["imgs"][:, 0].mean(1, keepdim=True), size=(h, w), mode="bilinear", antialias=True)
    m = F.avg_pool2d(grey, 5, 1, 2, count_include_pad=False)
    std = (F.avg_pool2d(grey**2, 5, 1, 2, count_include_pad=False) - m * m).clamp_min(0).sqrt()[0, 0]
    edge, occ = edge & ok, occ & ok & ~edge
    rest = ok & ~edge & ~occ
    return g.double(), dict(all=ok, flat=rest & (std <= 0.03), textured=rest & (std > 0.03), edge=edge, occluded=occ)


def upsampled_initial(depth: torch.Tensor, f: int) -> torch.Tensor:
    """The initial map on the ×f grid as the refinement starts from it (bilinear over valid pixels)."""
    from rmvsnet.pipeline.refine import _upsample_valid, _valid_up

    size = (depth.shape[0] * f, depth.shape[1] * f)
    ok = depth > 0
    d = _upsample_valid(depth[None].double(), ok[None], size, "bilinear")
    return torch.where(_valid_up(ok[None], size), d, torch.zeros_like(d))[0]


def class_metrics(init: torch.Tensor, out: torch.Tensor, gt: torch.Tensor, classes: dict, rng: float) -> dict:
    res = {}
    for k, m in classes.items():
        ok = m & (init > 0) & (out > 0)
        e0, e1 = (init - gt).abs()[ok] / rng, (out - gt).abs()[ok] / rng
        near = e0 <= 0.02
        res[k] = dict(near=int(near.sum()),
                      med0=float(e0[near].median()) if near.any() else float("nan"),
                      med1=float(e1[near].median()) if near.any() else float("nan"),
                      w1=(float((e0 <= 0.01).double().mean()), float((e1 <= 0.01).double().mean())),
                      w025=(float((e0 <= 0.0025).double().mean()), float((e1 <= 0.0025).double().mean())))
    return res


PLANE_BINS = (0.0, 0.25, 0.5, 1.0, 2.0, float("inf"))


def plane_bins(init: torch.Tensor, out: torch.Tensor, gt: torch.Tensor, ok: torch.Tensor, c: dict) -> list:
    """The near pixels by their initial error in plane steps (local inverse-depth interval): per bin of
    PLANE_BINS, (share of the near pixels, median initial error, median refined error), in planes."""
    rng = c["dmax"] - c["dmin"]
    iv = init**2 * (1 / c["dmin"] - 1 / c["dmax"]) / (c["D"] - 1)
    ok = ok & (init > 0) & (out > 0)
    near = ok & ((init - gt).abs() / rng <= 0.02)
    p0, p1 = ((init - gt).abs() / iv)[near], ((out - gt).abs() / iv)[near]
    res = []
    for lo, hi in zip(PLANE_BINS[:-1], PLANE_BINS[1:], strict=True):
        b = (p0 >= lo) & (p0 < hi)
        res.append((float(b.double().mean()), float(p0[b].median()) if b.any() else float("nan"),
                    float(p1[b].median()) if b.any() else float("nan")))
    return res


def _view_job(job: tuple) -> list:
    """One reference view: the network (cached), then the refinement at ×1 and ×2 and its metrics."""
    a, cfg_kwargs, (kind, seed, ref) = job
    torch.set_num_threads(a.threads)
    size = tuple(int(x) for x in a.size.lower().split("x"))
    root = _scene_root(a.scenes_dir, kind, seed, size, a.views, a.num_depth)
    c = network_case(root, ref, a.regularizer, a.num_depth, weights=a.weights)
    res = []
    for f in (1, 2):
        gt, classes = gt_and_classes(c, kind, seed, f)
        t = time.process_time()
        out = refine(refinement_inputs(c), RefinementConfig(upsample=f, **cfg_kwargs))[0].double()
        dt = time.process_time() - t
        init = upsampled_initial(c["depth"], f)
        res.append((f, class_metrics(init, out, gt, classes, c["dmax"] - c["dmin"]), c["net_seconds"], dt,
                    plane_bins(init, out, gt, classes["all"], c)))
    return res


def accuracy(a: argparse.Namespace, cfg_kwargs: dict) -> None:
    size = tuple(int(x) for x in a.size.lower().split("x"))
    rows = {1: [], 2: []}
    print(f"{a.regularizer}, {size[0]}×{size[1]} images, {a.views} views in the scene, 5 per reference, "
          f"D = {a.num_depth} inverse-depth planes; errors as fractions of the depth range; near = initial "
          f"error ≤ 2 % of the range; refinement {cfg_kwargs or 'defaults'}; CPU s with {torch.get_num_threads()} "
          "thread(s)\n")
    print("| view | × | near median before → after (ratio) | ≤ 1 % before → after | ≤ 0.25 % before → after "
          "| net CPU s | refine CPU s |")
    print("|---|---|---|---|---|---|---|")
    scenes = ([(k, int(s)) for k, s in (x.split(":") for x in a.scenes.split(","))] if a.scenes else
              [(k, int(s)) for k in a.kinds.split(",") for s in a.seeds.split(",")])
    jobs = [(kind, seed, int(r)) for kind, seed in scenes for r in a.refs.split(",")]
    if a.jobs > 1:  # one process per view, each single-threaded
        from concurrent.futures import ProcessPoolExecutor

        with ProcessPoolExecutor(a.jobs) as pool:
            results = list(pool.map(_view_job, [(a, cfg_kwargs, j) for j in jobs]))
    else:
        results = [_view_job((a, cfg_kwargs, j)) for j in jobs]
    for (kind, seed, ref), res in zip(jobs, results, strict=True):
        for f, m, net_s, dt, _ in res:
            rows[f].append(m)
            r = m["all"]
            print(f"| {kind} {seed} / {ref} | {f} | {r['med0']:.5f} → {r['med1']:.5f} "
                  f"({r['med1'] / r['med0']:.3f}) "
                  f"| {r['w1'][0]:.3f} → {r['w1'][1]:.3f} | {r['w025'][0]:.3f} → {r['w025'][1]:.3f} "
                  f"| {net_s:.1f} | {dt:.1f} |", flush=True)
    print("\nPer class, median over the views of the near-pixel median ratio (after / before), and the mean "
          "change of the fraction within 1 % / 0.25 % of the range:\n")
    print("| class | ×1 ratio | ×1 Δ≤1 % | ×1 Δ≤0.25 % | ×2 ratio | ×2 Δ≤1 % | ×2 Δ≤0.25 % |")
    print("|---|---|---|---|---|---|---|")
    for k in CLASSES:
        cells = []
        for f in (1, 2):
            rs = rows[f]
            ratio = np.median([r[k]["med1"] / r[k]["med0"] for r in rs if r[k]["near"] >= 20])
            d1 = np.mean([r[k]["w1"][1] - r[k]["w1"][0] for r in rs])
            d2 = np.mean([r[k]["w025"][1] - r[k]["w025"][0] for r in rs])
            cells += [f"{ratio:.3f}", f"{d1:+.3f}", f"{d2:+.3f}"]
        print(f"| {k} | " + " | ".join(cells) + " |")
    if a.bins:
        names = [f"[{lo:g}, {hi:g})" for lo, hi in zip(PLANE_BINS[:-1], PLANE_BINS[1:], strict=True)]
        print("\nNear pixels by initial error in plane steps: share of the near pixels, median error before → "
              "after (planes)\n")
        print("| view | × | " + " | ".join(names) + " |")
        print("|---|---|" + "---|" * len(names))
        for (kind, seed, ref), res in zip(jobs, results, strict=True):
            for f, _, _, _, bins in res:
                print(f"| {kind} {seed} / {ref} | {f} | "
                      + " | ".join(f"{sh:.2f}: {b0:.2f} → {b1:.2f}" for sh, b0, b1 in bins) + " |")


# ------------------------------------------------------------------------------------------ speed
def _look_at(center, target, up=(0.0, -1.0, 0.0)) -> np.ndarray:
    c = np.asarray(center, dtype=np.float64)
    z = np.asarray(target, dtype=np.float64) - c
    z /= np.linalg.norm(z)
    x = np.cross(np.asarray(up), z)
    x /= np.linalg.norm(x)
    E = np.eye(4)
    E[:3, :3] = np.stack([x, np.cross(z, x), z])
    E[:3, 3] = -E[:3, :3] @ c
    return E


def plane_views(width: int, height: int, num_sources: int = 4, seed: int = 0) -> dict:
    """A textured plane seen by a reference and ``num_sources`` cameras (float32 images, B = 1)."""
    rng = np.random.default_rng(seed)
    f = 1.2 * width
    K = np.array([[f, 0, (width - 1) / 2], [0, f, (height - 1) / 2], [0, 0, 1.0]])
    target = np.array([0.0, 0.0, 4.0])
    Es = [_look_at([0, 0, 0], target)]
    for i in range(num_sources):
        ang = 2 * np.pi * i / num_sources
        Es.append(_look_at([0.4 * np.cos(ang), 0.4 * np.sin(ang), 0.0], target))
    n = np.array([0.3, -0.2, -1.0])
    n /= np.linalg.norm(n)
    c = n @ target
    ax = np.cross(n, [0.0, 1.0, 0.0])
    ax /= np.linalg.norm(ax)
    bx = np.cross(n, ax)
    freq = rng.normal(size=(8, 2)) * width / 40.0
    phase = rng.uniform(0, 2 * np.pi, (8, 3))
    u, v = np.meshgrid(np.arange(width), np.arange(height))
    pix = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(K).T
    images, depth = [], None
    for k, E in enumerate(Es):
        R, t = E[:3, :3], E[:3, 3]
        C = -R.T @ t
        rays = pix @ R
        s = (c - n @ C) / (rays @ n)
        X = C + s[..., None] * rays
        st = np.stack([X @ ax, X @ bx], -1)
        images.append((0.5 + 0.2 * np.sin(2 * np.pi * (st @ freq.T)[..., None] + phase).sum(-2) / 2).clip(0, 1))
        depth = s if k == 0 else depth
    T = lambda x: torch.from_numpy(np.ascontiguousarray(x)).float()  # noqa: E731
    img = torch.stack([T(im).permute(2, 0, 1) for im in images])[None]
    return dict(img=img, depth=T(depth)[None], K=torch.from_numpy(K), E=[torch.from_numpy(E) for E in Es])


def speed(a: argparse.Namespace, cfg_kwargs: dict) -> None:
    W, H = 1600, 1200
    v = plane_views(W, H)
    low = F.interpolate(v["depth"][:, None], size=(H // 4, W // 4), mode="bilinear", antialias=True)[:, 0]
    init = low * 1.01
    S = len(v["E"]) - 1
    K = v["K"][None].double()
    inp = RefinementInputs(v["img"][:, 0], v["img"][:, 1:], K, v["E"][0][None], K[:, None].repeat(1, S, 1, 1),
                           torch.stack(v["E"][1:])[None], init, 0.02 * init, init > 0)
    print(f"torch {torch.__version__}, {torch.get_num_threads()} thread(s); refinement at ×2 of a "
          f"{W // 4}×{H // 4} map against {W}×{H} images, {S} sources, {cfg_kwargs or 'defaults'}\n")
    print("| stage | CPU s / view | wall s / view |")
    print("|---|---|---|")
    for _ in range(a.repeats):
        t, w = time.process_time(), time.perf_counter()
        refine(inp, RefinementConfig(upsample=2, **cfg_kwargs))
        print(f"| refinement ×2 | {time.process_time() - t:.1f} | {time.perf_counter() - w:.1f} |", flush=True)
    if a.network:
        from rmvsnet.cli._common import load_model
        from rmvsnet.data.scene import Scene
        from rmvsnet.pipeline.depth import DepthOptions, estimate_view_depth

        root = _scene_root(a.scenes_dir, "ring", 61900, (W, H), 6, 256)
        scene = Scene.from_folder(root)
        model = load_model("gru", None)
        for refine_it in (False, True):
            opts = DepthOptions(num_views=5, num_depth=256, refine=refine_it,
                                refinement=RefinementConfig(upsample=2, **cfg_kwargs))
            t, w = time.process_time(), time.perf_counter()
            estimate_view_depth(scene, 0, model, opts)
            print(f"| `estimate_view_depth` {'with' if refine_it else 'without'} refinement (D = 256) "
                  f"| {time.process_time() - t:.1f} | {time.perf_counter() - w:.1f} |", flush=True)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--speed", action="store_true", help="seconds per view at 1600×1200 instead of accuracy")
    p.add_argument("--network", action="store_true", help="--speed: time the network in the same run")
    p.add_argument("--repeats", type=int, default=2)
    p.add_argument("--regularizer", default="gru", help="gru (shipped weights) or zncc")
    p.add_argument("--weights", help="named weights instead of the regularizer's shipped ones (authors-dtu)")
    p.add_argument("--seeds", default="61001,61002", help="scene seeds (40000-49999 are the tuning seeds)")
    p.add_argument("--kinds", default="ring,walk")
    p.add_argument("--scenes", help="KIND:SEED,... instead of every kind with every seed")
    p.add_argument("--refs", default="0,2,4", help="reference views per scene")
    p.add_argument("--size", default="640x512", help="image size WxH")
    p.add_argument("--views", type=int, default=6, help="views per generated scene")
    p.add_argument("--num-depth", type=int, default=192)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--jobs", type=int, default=1, help="reference views measured in parallel processes")
    p.add_argument("--bins", action="store_true", help="also the near pixels by initial error in plane steps")
    p.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE", help="RefinementConfig overrides")
    p.add_argument("--scenes-dir", default=os.path.join(tempfile.gettempdir(), "rmvsnet_refinement_scenes"))
    a = p.parse_args(argv)
    torch.set_num_threads(a.threads)
    cfg_kwargs = {}
    for kv in a.set:
        k, v = kv.split("=", 1)
        d = getattr(RefinementConfig, k)
        cfg_kwargs[k] = None if v == "None" else (int(v) if d is None else type(d)(v))
    if a.speed:
        speed(a, cfg_kwargs)
    else:
        accuracy(a, cfg_kwargs)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
