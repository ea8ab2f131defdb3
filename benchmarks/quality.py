"""The project's depth-quality yardstick (issue #15): held-out synthetic scenes of every family plus real
photos, for every model, through the code path ``rmvsnet depth`` uses. Prints a markdown table.

    python benchmarks/quality.py --quick                       # one scene per family, 2 reference views
    python benchmarks/quality.py --json quality.json           # the full default
    python benchmarks/quality.py --models gru --weights new.pt --json cand.json   # a candidate checkpoint
    python benchmarks/quality.py --merge a.json,b.json --json all.json    # one table from runs split by model

Synthetic scenes: seeds >= 50000 (reserved for held-out benchmark scenes: never trained or tuned on),
two per family (objects, walk, wide, lowtex, repeat), 640x512, 5 views per scene, references 1-3 (quick:
1 and 3), each swept with all 5 views over D = 192 inverse-depth planes on the view's range
(``estimate_view_depth`` with ``DepthOptions`` defaults except num_depth; no refinement unless --refine).
Metrics at the network's 1/4 resolution on the pixels with valid GT (a missing prediction counts as a
failure; its error as the whole range):

* within 1 %: |d - d_gt| < 0.01 (d_max - d_min);
* within 2 intervals: |1/d - 1/d_gt| < 2 (1/d_min - 1/d_max) / (192 - 1), two plane spacings of the
  D = 192 inverse-depth sampling (the same threshold for the 2D = 384 row);
* MAE: mean |d - d_gt| / (d_max - d_min).

Real data: the Middlebury 2014 Motorcycle pair (scikit-image's copy, 740x500, two views) for every model
and OpenCV's StereoSGBM (its holes filled with the nearest valid disparity along the row, so every method
is scored on the same pixels); the DTU scan 65 photos (12 views at 640x480 with DTU's cameras, MVSNet
layout with masks/; test data beside the repository, not distributed; skipped when absent), scored by the
fraction of each object mask the depth map covers at probability >= 0.3 and the fraction of mask pixels whose depth lies
inside the masks' visual hull along the pixel's ray, with pictures in --out.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import tempfile
import time
from pathlib import Path

import numpy as np

FAMILIES = ("objects", "walk", "wide", "lowtex", "repeat")
HELDOUT_SEED = 50000  # seeds >= 50000 are held out (rmvsnet.data.synthetic.families)
SIZE = (640, 512)
SCENE_VIEWS = 5
NUM_DEPTH = 192
PROB_THRESHOLD = 0.3
#: probability thresholds of the DTU rows' coverage curve (is a coverage change calibration or real?)
CURVE_THRESHOLDS = (0.1, 0.2, 0.3, 0.4, 0.5)
REPO = Path(__file__).resolve().parents[1]
DTU_DIR = REPO.parent / "shared" / "realdata" / "dtu_scan65_12v"
DEFAULT_MODELS = "gru,gru-2d,spatial,wta,cnn3d,zncc,authors-dtu,authors-synthetic"
LABELS = {
    "gru": "gru (shipped)", "gru-2d": "gru, 2D = 384 planes", "spatial": "spatial", "wta": "wta",
    "cnn3d": "cnn3d (MVSNet 3D U-Net)", "cnn3d-window": "cnn3d-window (its U-Net on 64-plane windows, stride 32)",
    "cnn3d-window16": "cnn3d-window, stride 16",
    "zncc": "zncc (7x7 sweep)", "authors-dtu": "authors-dtu (DTU-trained)",
    "authors-synthetic": "authors-synthetic (authors-dtu fine-tuned on generated scenes)",
    "candidate": "candidate (--weights)", "opencv-sgbm": "OpenCV StereoSGBM (holes filled)",
}


def family_seeds(family: str, count: int) -> list[int]:
    """Held-out seeds of a family: 50000 + 100 i + k for family index i and scene k.

    Example:
        >>> family_seeds("walk", 2)
        [50100, 50101]
    """
    return [HELDOUT_SEED + 100 * FAMILIES.index(family) + k for k in range(count)]


# ----------------------------------------------------------------------------- scoring (pure functions)


def score_depth(pred: np.ndarray, gt: np.ndarray, dmin: float, dmax: float, num_depth: int = NUM_DEPTH) -> dict:
    """Within-1 %-of-range, within-2-intervals and MAE (fraction of range) of ``pred`` on GT-valid pixels.

    ``gt`` valid: finite and > 0. A missing prediction (0, NaN, inf) counts as a failure in both
    fractions and as an error of the whole range in the MAE. The interval is the inverse-depth plane
    spacing ``(1/dmin - 1/dmax) / (num_depth - 1)``.

    Example:
        >>> gt = np.array([[1.0, 2.0], [4.0, 0.0]])
        >>> pred = np.array([[1.02, 2.5], [0.0, 3.0]])
        >>> s = score_depth(pred, gt, 1.0, 5.0, num_depth=5)  # interval 0.2 in 1/d
        >>> [round(s[k], 4) for k in ("within_1pct", "within_2int", "mae")]
        [0.3333, 0.6667, 0.3767]
    """
    pred = np.asarray(pred, dtype=np.float64)
    gt = np.asarray(gt, dtype=np.float64)
    if pred.shape != gt.shape:
        raise ValueError(f"prediction {pred.shape} and GT {gt.shape} differ in shape")
    valid = np.isfinite(gt) & (gt > 0)
    n = int(valid.sum())
    if n == 0:
        return {"within_1pct": math.nan, "within_2int": math.nan, "mae": math.nan, "n": 0}
    p, g = pred[valid], gt[valid]
    have = np.isfinite(p) & (p > 0)
    rng = dmax - dmin
    err = np.where(have, np.abs(np.where(have, p, 1.0) - g), rng)
    inv_err = np.where(have, np.abs(1.0 / np.where(have, p, 1.0) - 1.0 / g), np.inf)
    interval = (1.0 / dmin - 1.0 / dmax) / (num_depth - 1)
    return {
        "within_1pct": float(((err < 0.01 * rng) & have).mean()),
        "within_2int": float((inv_err < 2 * interval).mean()),
        "mae": float(err.mean() / rng),
        "n": n,
    }


def mean_scores(rows: list[dict]) -> dict:
    """Mean of each metric over views (each view weighs the same), NaN-free views only.

    Example:
        >>> mean_scores([{"within_1pct": 0.5, "within_2int": 1.0, "mae": 0.1, "n": 4},
        ...              {"within_1pct": 0.7, "within_2int": 0.0, "mae": 0.3, "n": 9}])["within_1pct"]
        0.6
    """
    keys = ("within_1pct", "within_2int", "mae")
    ok = [r for r in rows if r["n"] > 0]
    if not ok:
        return {k: math.nan for k in keys} | {"views": 0}
    return {k: float(np.mean([r[k] for r in ok])) for k in keys} | {"views": len(ok)}


def fill_row_holes(disp: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """Each invalid pixel takes the nearest valid value on its row (the left one on a tie); rows with no
    valid pixel stay as they are.

    Example:
        >>> d = np.array([[0.0, 5.0, 0.0, 0.0, 0.0, 9.0, 0.0]])
        >>> fill_row_holes(d, d > 0).tolist()
        [[5.0, 5.0, 5.0, 5.0, 9.0, 9.0, 9.0]]
    """
    out = np.array(disp, dtype=np.float64, copy=True)
    H, W = out.shape
    cols = np.arange(W)
    for y in range(H):
        v = np.nonzero(valid[y])[0]
        if v.size == 0 or v.size == W:
            continue
        right = np.searchsorted(v, cols)  # first valid column >= x
        left = np.clip(right - 1, 0, v.size - 1)
        right = np.clip(right, 0, v.size - 1)
        dl, dr = np.abs(cols - v[left]), np.abs(v[right] - cols)
        pick = np.where(dl <= dr, v[left], v[right])
        holes = ~valid[y]
        out[y, holes] = out[y, pick[holes]]
    return out


def mask_scores(depth: np.ndarray, prob: np.ndarray, mask: np.ndarray, hull_lo: np.ndarray | None = None,
                hull_hi: np.ndarray | None = None, threshold: float = PROB_THRESHOLD) -> dict:
    """Of the mask's pixels: the fraction with a depth at probability >= ``threshold`` (coverage), and the
    fraction whose depth lies in ``[hull_lo, hull_hi]`` (the visual hull's interval on that pixel's ray;
    pixels where the hull has no interval count as outside).

    Example:
        >>> m = np.array([[True, True], [True, False]])
        >>> d = np.array([[5.0, 6.0], [9.0, 1.0]]); p = np.array([[0.9, 0.2], [0.5, 0.9]])
        >>> s = mask_scores(d, p, m, np.full((2, 2), 4.0), np.full((2, 2), 8.0))
        >>> round(s["coverage"], 4), round(s["in_hull"], 4)
        (0.6667, 0.6667)
    """
    m = mask.astype(bool)
    n = int(m.sum())
    if n == 0:
        return {"coverage": math.nan, "in_hull": math.nan, "mask_pixels": 0}
    ok = np.isfinite(depth) & (depth > 0)
    out = {"coverage": float((ok & (prob >= threshold))[m].mean()), "mask_pixels": n}
    if hull_lo is not None:
        inside = ok & np.isfinite(hull_lo) & (depth >= hull_lo) & (depth <= hull_hi)
        out["in_hull"] = float(inside[m].mean())
        for t in CURVE_THRESHOLDS:  # coverage, and the in-hull fraction of the covered mask pixels, per threshold
            cov = (ok & (prob >= t))[m]
            out[f"coverage@{t:g}"] = float(cov.mean())
            out[f"in_hull_of_covered@{t:g}"] = float(inside[m][cov].mean()) if cov.any() else math.nan
    return out


def visual_hull_intervals(masks: list[np.ndarray], Ks: list[np.ndarray], Es: list[np.ndarray],
                          dmin: float, dmax: float, ref: int, shape: tuple[int, int], res: int = 96,
                          ) -> tuple[np.ndarray, np.ndarray]:
    """Per-pixel [z_min, z_max] (at ``shape``, the depth map's grid) of the masks' visual hull seen from
    view ``ref``, by voxel carving: a voxel is kept when it projects inside every mask that sees it (voxels
    outside an image are not carved by it). The interval is widened by one voxel diagonal; NaN where no
    voxel projects. ``Ks`` are at the masks' resolution.
    """
    # bounding box: the reference's masked frustum between dmin and dmax
    H, W = masks[ref].shape
    ys, xs = np.nonzero(masks[ref])
    pix = np.stack([xs, ys, np.ones_like(xs)], 1).astype(np.float64)
    rays = pix @ np.linalg.inv(Ks[ref]).T
    R, t = Es[ref][:3, :3], Es[ref][:3, 3]
    pts = np.concatenate([(rays * z - t) @ R for z in (dmin, dmax)])  # camera -> world: R^T (x - t)
    lo, hi = pts.min(0), pts.max(0)
    for _ in range(2):  # carve coarse, shrink the box to the survivors, carve fine
        axes = [np.linspace(lo[i], hi[i], res) for i in range(3)]
        X = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
        keep = np.ones(len(X), dtype=bool)
        for m, K, E in zip(masks, Ks, Es, strict=True):
            x = X @ E[:3, :3].T + E[:3, 3]
            z = x[:, 2]
            u = np.round(K[0, 0] * x[:, 0] / z + K[0, 1] * x[:, 1] / z + K[0, 2]).astype(np.int64)
            v = np.round(K[1, 1] * x[:, 1] / z + K[1, 2]).astype(np.int64)
            inside = (z > 0) & (u >= 0) & (u < m.shape[1]) & (v >= 0) & (v < m.shape[0])
            hit = np.zeros(len(X), dtype=bool)
            hit[inside] = m[v[inside], u[inside]]
            keep &= hit | ~inside
        step = (hi - lo) / (res - 1)
        X = X[keep]
        if len(X) == 0:
            nan = np.full(shape, np.nan)
            return nan, nan
        lo, hi = X.min(0) - step, X.max(0) + step
    x = X @ Es[ref][:3, :3].T + Es[ref][:3, 3]
    z = x[:, 2]
    h, w = shape
    sx, sy = w / W, h / H  # depth-map grid: pixel centres at integers of the scaled image
    u = np.round((Ks[ref][0, 0] * x[:, 0] / z + Ks[ref][0, 1] * x[:, 1] / z + Ks[ref][0, 2] + 0.5) * sx - 0.5)
    v = np.round((Ks[ref][1, 1] * x[:, 1] / z + Ks[ref][1, 2] + 0.5) * sy - 0.5)
    ok = (u >= 0) & (u < w) & (v >= 0) & (v < h)
    idx = (v[ok] * w + u[ok]).astype(np.int64)
    zlo = np.full(h * w, np.inf)
    zhi = np.full(h * w, -np.inf)
    np.minimum.at(zlo, idx, z[ok])
    np.maximum.at(zhi, idx, z[ok])
    pad = float(np.linalg.norm(step))
    zlo, zhi = zlo - pad, zhi + pad
    none = ~np.isfinite(zlo)
    zlo[none], zhi[none] = np.nan, np.nan
    return zlo.reshape(h, w), zhi.reshape(h, w)


# ----------------------------------------------------------------------------- models and runs


def load_model(name: str, weights: str | None, candidate_model: str = "gru"):
    """The model of a benchmark row (``gru-2d`` is the shipped GRU, swept with twice the planes;
    ``cnn3d-window16`` the shipped cnn3d weights in 64-plane windows at stride 16)."""
    from rmvsnet import weights as W

    loader = getattr(W, "load_weights_option", None)
    if name == "candidate":
        return loader(candidate_model, weights) if loader else W.load_pretrained(candidate_model, weights)
    if name.startswith("authors-"):  # the shipped weights --weights names (authors-dtu, authors-synthetic)
        if name not in getattr(W, "NAMED_WEIGHTS", ()) or loader is None:
            raise LookupError(f"rmvsnet.weights does not know {name!r} yet")
        return loader("gru", name)
    if name == "cnn3d-window16":  # the sliding window at stride 16 (the middle 16 planes of each window kept)
        from rmvsnet.models import build_model

        return W.load_state_into(build_model("cnn3d-window", cnn3d_stride=16), W.shipped_path("cnn3d"), "cnn3d").eval()
    return W.load_pretrained("gru" if name == "gru-2d" else name)


def depth_options(name: str, num_views: int, refine: bool, backend: str, direction: str | None = None,
                  subplane: int | None = None):
    from rmvsnet.pipeline.depth import DepthOptions

    kw = {"num_views": num_views, "num_depth": 2 * NUM_DEPTH if name == "gru-2d" else NUM_DEPTH, "refine": refine}
    fields = {f.name for f in dataclasses.fields(DepthOptions)}
    if "backend" in fields:
        kw["backend"] = backend
    if direction is not None and "direction" in fields:
        kw["direction"] = direction
    if subplane is not None and "subplane" in fields:
        kw["subplane"] = subplane
    return DepthOptions(**kw)


def run_view(scene, ref: int, model, opts):
    from rmvsnet.pipeline.depth import estimate_view_depth

    vd = estimate_view_depth(scene, ref, model, opts)
    pred = vd.refined if vd.refined is not None else vd.depth
    return vd, pred


def sgbm_motorcycle(scene) -> np.ndarray:
    """OpenCV StereoSGBM depth (mm) of the Motorcycle left view at image resolution, holes filled."""
    import cv2

    from rmvsnet.data.middlebury import MOTORCYCLE

    left, right = scene.load_view(0).image, scene.load_view(1).image
    gl = cv2.cvtColor((left * 255).astype(np.uint8), cv2.COLOR_RGB2GRAY)
    gr = cv2.cvtColor((right * 255).astype(np.uint8), cv2.COLOR_RGB2GRAY)
    bs = 5
    sg = cv2.StereoSGBM_create(minDisparity=0, numDisparities=288, blockSize=bs, P1=8 * bs * bs, P2=32 * bs * bs,
                               uniquenessRatio=10, speckleWindowSize=100, speckleRange=2, disp12MaxDiff=1,
                               mode=cv2.STEREO_SGBM_MODE_SGBM_3WAY)
    disp = sg.compute(gl, gr).astype(np.float64) / 16.0
    disp = fill_row_holes(disp, disp > 0)
    K0, K1 = scene.load_view(0).K, scene.load_view(1).K
    doffs = K1[0, 2] - K0[0, 2]
    return np.where(disp > 0, K0[0, 0] * MOTORCYCLE["baseline"] / (disp + doffs), 0.0)


def main(argv: list[str] | None = None) -> dict:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--models", default=DEFAULT_MODELS, help=f"comma list (default {DEFAULT_MODELS}); "
                   "--weights adds 'candidate'")
    p.add_argument("--weights", help="candidate checkpoint (.pt or Lightning .ckpt) of the GRU: the row 'candidate'")
    p.add_argument("--candidate-model", default="gru",
                   help="the regularizer of the --weights checkpoint (default gru; e.g. spatial, wta, cnn3d)")
    p.add_argument("--families", default=",".join(FAMILIES) + ",motorcycle,dtu",
                   help="synthetic families and real sets (motorcycle, dtu)")
    p.add_argument("--quick", action="store_true", help="one scene per family, 2 reference views")
    p.add_argument("--scenes", type=int, default=2, help="scenes per family (default 2)")
    p.add_argument("--refine", action="store_true", help="add the variational refinement")
    p.add_argument("--json", help="write the results here")
    p.add_argument("--out", default=os.path.join(tempfile.gettempdir(), "rmvsnet_quality"),
                   help="scenes cache and pictures")
    p.add_argument("--dtu", default=str(DTU_DIR), help="DTU scan 65 scene folder (default: the development "
                   "copy beside the repository, test data that is not distributed)")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--backend", choices=("torch", "native"), default="torch")
    p.add_argument("--direction", choices=("both", "forward", "backward"),
                   help="the sweep (default: rmvsnet depth's, DepthOptions.direction)")
    p.add_argument("--subplane", type=int, help="planes each side of the winner in the depth (default: rmvsnet "
                   "depth's, DepthOptions.subplane; 0: the winning plane's depth)")
    p.add_argument("--merge", help="comma list of --json files of runs with the same settings (e.g. split by "
                   "--models to use several processes): print and write their union, run nothing")
    a = p.parse_args(argv)
    if a.merge:
        return merge_reports([Path(f) for f in a.merge.split(",")], a.json)
    if a.backend == "torch":  # faster than the native kernels on AVX2-only CPUs; set before rmvsnet is imported
        os.environ["RMVSNET_NATIVE"] = "0"

    import torch
    from tqdm import tqdm

    from rmvsnet.data.scene import Scene
    from rmvsnet.data.synthetic import generate_scene
    from rmvsnet.pipeline.depth_eval import gt_at_resolution

    torch.set_num_threads(a.threads)
    t_start = time.time()
    out = Path(a.out)
    models = [m for m in a.models.split(",") if m]
    if a.weights:
        models.append("candidate")
    sets = [f for f in a.families.split(",") if f]
    fams = [f for f in sets if f in FAMILIES]
    unknown = [f for f in sets if f not in FAMILIES + ("motorcycle", "dtu")]
    if unknown:
        p.error(f"unknown families {unknown}")
    n_scenes = 1 if a.quick else a.scenes
    refs = (1, 3) if a.quick else (1, 2, 3)
    notes: list[str] = []

    # held-out synthetic scenes (cached; generation is deterministic)
    scenes = {}
    for fam in tqdm(fams, desc="scenes", unit="family"):
        for seed in family_seeds(fam, n_scenes):
            root = out / "scenes" / f"{fam}_{seed}_{SIZE[0]}x{SIZE[1]}_v{SCENE_VIEWS}"
            if not (root / "pair.txt").exists():
                generate_scene(root, seed=seed, num_views=SCENE_VIEWS, size=SIZE, kind=fam, num_depth=NUM_DEPTH)
            scenes[(fam, seed)] = Scene.from_folder(root)
    moto = dtu = None
    if "motorcycle" in sets:
        try:
            from rmvsnet.data.middlebury import motorcycle_scene

            root = out / "scenes" / "motorcycle_full"
            if not (root / "pair.txt").exists():
                motorcycle_scene(root, scale=1.0, num_depth=NUM_DEPTH)
            moto = Scene.from_folder(root)
        except ImportError as e:
            notes.append(f"motorcycle skipped: {e}")
    if "dtu" in sets:
        if (Path(a.dtu) / "pair.txt").exists():
            dtu = Scene.from_folder(a.dtu)
        else:
            notes.append(f"dtu skipped: {a.dtu} not found")
    dtu_refs = (0, 5) if a.quick else (0, 3, 6, 9)

    config = {"size": list(SIZE), "views": SCENE_VIEWS, "num_depth": NUM_DEPTH, "refs": list(refs),
              "scenes_per_family": n_scenes, "seeds": {f: family_seeds(f, n_scenes) for f in fams},
              "refine": a.refine, "backend": a.backend, "threads": a.threads, "quick": a.quick,
              "direction": a.direction or getattr(depth_options("gru", 2, False, a.backend), "direction", "forward"),
              "subplane": getattr(depth_options("gru", 2, False, a.backend, None, a.subplane), "subplane", 0),
              "dtu_refs": list(dtu_refs) if dtu else []}
    results: dict = {}
    tasks = sum(len(refs) for _ in scenes) + (1 if moto else 0) + (len(dtu_refs) if dtu else 0)
    bar = tqdm(total=tasks * len(models), desc="depth", unit="view")
    hulls: dict = {}
    for name in models:
        try:
            model = load_model(name, a.weights, a.candidate_model)
        except Exception as e:  # no weights for this row
            notes.append(f"{name} skipped: {e}")
            bar.update(tasks)
            continue
        row = {"families": {}, "real": {}, "seconds_per_view": math.nan}
        secs, nviews = 0.0, 0
        try:
            opts = depth_options(name, SCENE_VIEWS, a.refine, a.backend, a.direction, a.subplane)
            for fam in fams:
                per_view = []
                for (f, _seed), scene in scenes.items():
                    if f != fam:
                        continue
                    for r in refs:
                        t = time.time()
                        vd, pred = run_view(scene, r, model, opts)
                        secs += time.time() - t
                        nviews += 1
                        gt = gt_at_resolution(scene.load_view(r, num_depth=NUM_DEPTH).depth, pred.shape)
                        per_view.append(score_depth(pred, gt, vd.depth_min, vd.depth_max))
                        bar.update()
                row["families"][fam] = mean_scores(per_view)
            if moto is not None:
                vd, pred = run_view(moto, 0, model, depth_options(name, 2, a.refine, a.backend, a.direction,
                                                                  a.subplane))
                gt = gt_at_resolution(moto.load_view(0, num_depth=NUM_DEPTH).depth, pred.shape)
                row["real"]["motorcycle"] = score_depth(pred, gt, vd.depth_min, vd.depth_max)
                bar.update()
            if dtu is not None:
                from rmvsnet.data.io import read_image
                from rmvsnet.pipeline.pictures import colorize_depth, colorize_probability, save_png

                per = []
                dopts = depth_options(name, 5, a.refine, a.backend, a.direction, a.subplane)
                for r in dtu_refs:
                    vd, pred = run_view(dtu, r, model, dopts)
                    if r not in hulls:
                        ids = dtu.ids
                        masks = [read_image(dtu.root / "masks" / f"{v:08d}.png")[..., 0] > 0.5 for v in ids]
                        lvs = [dtu.load_view(v, with_depth=False) for v in ids]
                        hulls[r] = visual_hull_intervals(masks, [lv.K for lv in lvs], [lv.E for lv in lvs],
                                                         vd.depth_min, vd.depth_max, ids.index(r), pred.shape)
                        hulls[r, "mask"] = gt_at_resolution(masks[ids.index(r)].astype(np.float32), pred.shape) > 0.5
                    s = mask_scores(pred, vd.prob, hulls[r, "mask"], *hulls[r])
                    per.append(s)
                    pic = out / "pictures"
                    save_png(pic / f"dtu_{r:02d}_{name}_depth.png", colorize_depth(pred, vd.depth_min, vd.depth_max))
                    save_png(pic / f"dtu_{r:02d}_{name}_prob.png", colorize_probability(vd.prob))
                    bar.update()
                row["real"]["dtu"] = {k: float(np.mean([s[k] for s in per])) for k in per[0] if k != "mask_pixels"}
        except (RuntimeError, MemoryError) as e:  # e.g. cnn3d out of memory
            notes.append(f"{name} stopped: {type(e).__name__}: {str(e).splitlines()[0][:120]}")
        row["seconds_per_view"] = secs / nviews if nviews else math.nan
        fam_means = [row["families"][f]["within_1pct"] for f in fams if f in row["families"]]
        row["synthetic_mean_within_1pct"] = float(np.mean(fam_means)) if fam_means else math.nan
        results[name] = row
        del model
        if a.json:  # after every model, so an interrupted run keeps what it measured
            write_report(a.json, {"config": config, "models": results, "notes": notes, "wall_s": time.time() - t_start,
                                  "partial": True})
    bar.close()

    # OpenCV SGBM on the Motorcycle pair
    if moto is not None:
        try:
            lv = moto.load_view(0, num_depth=NUM_DEPTH)
            h, w = lv.image.shape[0] // 4, lv.image.shape[1] // 4
            sg = gt_at_resolution(sgbm_motorcycle(moto).astype(np.float32), (h, w))
            gt = gt_at_resolution(lv.depth, (h, w))
            results["opencv-sgbm"] = {"families": {}, "real": {"motorcycle": score_depth(sg, gt, lv.depth_min,
                                                                                        lv.depth_max)},
                                      "synthetic_mean_within_1pct": math.nan, "seconds_per_view": math.nan}
        except ImportError as e:
            notes.append(f"opencv-sgbm skipped: {e}")

    report = {"config": config, "models": results, "notes": notes, "wall_s": time.time() - t_start}
    print_table(report, fams)
    if a.json:
        write_report(a.json, report)
    return report


def write_report(path: str | Path, report: dict) -> None:
    from rmvsnet.data.io import write_text

    write_text(Path(path), json.dumps(report, indent=1, default=float) + "\n")


def merge_reports(paths: list[Path], out: str | None) -> dict:
    """One report from several runs with the same configuration (models in file order; wall times add up)."""
    reports = [json.loads(p.read_text()) for p in paths]
    keys = ("size", "views", "num_depth", "refs", "scenes_per_family", "seeds", "refine", "subplane")
    for p, r in zip(paths[1:], reports[1:], strict=True):
        if any(r["config"].get(k) != reports[0]["config"].get(k) for k in keys):
            raise SystemExit(f"{p}: different settings from {paths[0]}")
    merged = {"config": reports[0]["config"], "models": {}, "notes": [], "wall_s": 0.0,
              "wall_s_per_run": [r["wall_s"] for r in reports]}
    for r in reports:
        merged["models"].update(r["models"])
        merged["notes"] += [n for n in r["notes"] if n not in merged["notes"]]
        merged["wall_s"] = max(merged["wall_s"], r["wall_s"])  # the runs overlap in time
    if "opencv-sgbm" in merged["models"]:  # the classical two-view baseline last
        merged["models"]["opencv-sgbm"] = merged["models"].pop("opencv-sgbm")
    fams = [f for f in FAMILIES if f in merged["config"]["seeds"]]
    print_table(merged, fams)
    if out:
        write_report(out, merged)
    return merged


def print_table(report: dict, fams: list[str]) -> None:
    c = report["config"]
    res = report["models"]
    print(f"\nheld-out synthetic scenes ({c['scenes_per_family']} per family, refs {c['refs']}), "
          f"{c['size'][0]}x{c['size'][1]}, {c['views']} views, D={c['num_depth']} inverse depth, "
          f"{'refined' if c['refine'] else 'no refinement'}; 1/4-resolution depth vs GT")
    print("within 1 % of range / within 2 intervals / MAE (fraction of range)\n")
    real = [k for k in ("motorcycle", "dtu") if any(k in r["real"] for r in res.values())]
    head = ["model"] + fams + (["synthetic mean 1 %"] if fams else [])
    head += ["Motorcycle" if k == "motorcycle" else "DTU scan 65: mask coverage / in hull" for k in real]
    head += ["s/view"]
    print("| " + " | ".join(head) + " |")
    print("|" + "---|" * len(head))

    def trio(m):
        return f"{m['within_1pct']:.3f} / {m['within_2int']:.3f} / {m['mae']:.4f}"

    for name, r in res.items():
        cells = [LABELS.get(name, name)]
        cells += [trio(r["families"][f]) if f in r["families"] else "" for f in fams]
        if fams:
            v = r["synthetic_mean_within_1pct"]
            cells.append("" if v != v else f"**{v:.3f}**")
        for k in real:
            m = r["real"].get(k)
            if m is None:
                cells.append("")
            elif k == "motorcycle":
                cells.append(trio(m))
            else:
                cells.append(f"{m['coverage']:.3f} / {m['in_hull']:.3f}")
        s = r["seconds_per_view"]
        cells.append("" if s != s else f"{s:.1f}")
        print("| " + " | ".join(cells) + " |")
    curve = {name: r["real"]["dtu"] for name, r in res.items() if "coverage@0.3" in r["real"].get("dtu", {})}
    if curve:
        print("\nDTU scan 65: mask coverage / in-hull fraction of the covered mask pixels, per probability threshold")
        print("| model | " + " | ".join(f"p >= {t:g}" for t in CURVE_THRESHOLDS) + " |")
        print("|" + "---|" * (len(CURVE_THRESHOLDS) + 1))
        for name, d in curve.items():
            cells = [f"{d[f'coverage@{t:g}']:.3f} / {d[f'in_hull_of_covered@{t:g}']:.3f}" for t in CURVE_THRESHOLDS]
            print(f"| {LABELS.get(name, name)} | " + " | ".join(cells) + " |")
    for n in report["notes"]:
        print(f"- {n}")
    print(f"\nwall time {report['wall_s'] / 60:.1f} min")


if __name__ == "__main__":
    main()
