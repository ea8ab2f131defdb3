"""End to end, as a user runs it: ``rmvsnet reconstruct SCENE -o OUT`` with its defaults (depth, refinement,
filtering, fusion) for each model, on held-out generated scenes of every benchmark family at the benchmark's
size, scored against the scene's ground-truth cloud and depth maps (issue #15: which model is the better
default end to end, not only on the depth benchmark). Prints a markdown table.

    python benchmarks/clouds.py                                   # gru and authors-synthetic, 2 scenes per family
    python benchmarks/clouds.py --models gru --per-family 1 --json clouds.json
    python benchmarks/clouds.py --models candidate --weights new.pt --candidate-model gru

Scenes: held-out seeds 50060 + 100 i + k (family index i, scene k; seeds >= 50000 are never trained or tuned
on, and these are not the depth benchmark's 50000 + 100 i + k for k < 10), 640x512, 6 views, D = 192
inverse-depth planes on each view's range (the cam files'), generated once into --work. Each model's run is
the CLI (the console script beside this Python) in a subprocess,
``rmvsnet reconstruct SCENE -o OUT --threads T [--weights W]``, so every default is the product's; a finished
run is reused (the CLI resumes).

Metrics:

* cloud: precision, recall and F-score at tau = 0.5 % and 1 % of the GT cloud's bounding-box diagonal
  (distances capped at 20 tau), as ``rmvsnet demo`` scores its cloud;
* depth: the final per-view maps (refined where refinement ran) against GT depth sampled at their pixel
  centres, within 1 % of the view's depth range (a missing pixel counts as a failure), mean over views.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from quality import FAMILIES, HELDOUT_SEED, score_depth  # noqa: E402

SEED_OFFSET = 60  # scene k of family i: HELDOUT_SEED + 100 i + SEED_OFFSET + k
SIZE = (640, 512)
VIEWS = 6
NUM_DEPTH = 192
TAUS = (0.005, 0.01)  # of the GT cloud's bounding-box diagonal


def cloud_seeds(family: str, count: int) -> list[int]:
    """Held-out seeds of a family for this benchmark.

    Example:
        >>> cloud_seeds("wide", 2)
        [50260, 50261]
    """
    return [HELDOUT_SEED + 100 * FAMILIES.index(family) + SEED_OFFSET + k for k in range(count)]


def model_args(name: str, weights: str | None, candidate_model: str) -> list[str]:
    """The CLI arguments that select a row's model."""
    if name == "gru":
        return []
    if name.startswith("authors-"):
        return ["--weights", name]
    if name == "candidate":
        if not weights:
            raise SystemExit("--models candidate needs --weights")
        return (["--regularizer", candidate_model] if candidate_model != "gru" else []) + ["--weights", weights]
    return ["--regularizer", name]


def score_run(scene_dir: Path, rec_dir: Path) -> dict:
    """Cloud and depth scores of one finished reconstruction."""
    from rmvsnet.data.scene import Scene
    from rmvsnet.pipeline.depth import read_view_depth
    from rmvsnet.pipeline.depth_eval import gt_at_resolution
    from rmvsnet.pipeline.evaluation import default_tau, evaluate_clouds
    from rmvsnet.pipeline.pointcloud import read_ply

    pred, _ = read_ply(rec_dir / "fused.ply")
    gt, _ = read_ply(scene_dir / "gt.ply")
    out: dict = {"points": int(len(pred))}
    for t in TAUS:
        tau = default_tau(gt, t)
        c = evaluate_clouds(pred, gt, tau=tau, max_dist=20 * tau)
        out[f"tau_{t:g}"] = {k: float(c[k]) for k in ("precision", "recall", "fscore")}
    scene = Scene.from_folder(scene_dir)
    views = []
    for v in range(len(scene)):
        vd = read_view_depth(rec_dir, v)
        d = vd.refined if vd.refined is not None else vd.depth
        g = gt_at_resolution(scene.load_view(v).depth, d.shape)  # GT at the prediction's pixel centres
        views.append(score_depth(d, g, vd.depth_min, vd.depth_max, vd.num_depth)["within_1pct"])
    out["depth_within_1pct"] = float(np.mean(views))
    return out


def main(argv: list[str] | None = None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--models", default="gru,authors-synthetic",
                   help="comma list: gru, spatial, wta, cnn3d, zncc, authors-dtu, authors-synthetic, candidate")
    p.add_argument("--weights", help="weights of the 'candidate' row")
    p.add_argument("--candidate-model", default="gru", help="the candidate's regularizer (default gru)")
    p.add_argument("--families", default=",".join(FAMILIES))
    p.add_argument("--per-family", type=int, default=2, help="scenes per family (default 2)")
    p.add_argument("--threads", type=int, default=1, help="torch threads of each run (default 1)")
    p.add_argument("--work", default=os.path.join(tempfile.gettempdir(), "rmvsnet_clouds"),
                   help="scenes and reconstructions (reused)")
    p.add_argument("--json", help="write the report here")
    a = p.parse_args(argv)

    from rmvsnet.data.synthetic import generate_scene

    work = Path(a.work)
    fams = [f for f in a.families.split(",") if f]
    models = [m for m in a.models.split(",") if m]
    tag = {m: (m if m != "candidate" else f"candidate_{Path(a.weights).stem}") for m in models}
    rows: dict = {m: {} for m in models}
    for fam in fams:
        for seed in cloud_seeds(fam, a.per_family):
            scene_dir = work / "scenes" / f"{fam}_{seed}"
            if not (scene_dir / "gt.ply").exists():
                generate_scene(scene_dir, seed=seed, num_views=VIEWS, size=SIZE, kind=fam, num_depth=NUM_DEPTH)
            for m in models:
                rec = work / "runs" / tag[m] / f"{fam}_{seed}"
                cmd = [str(Path(sys.executable).with_name("rmvsnet")), "reconstruct", str(scene_dir), "-o", str(rec),
                       "--threads", str(a.threads), *model_args(m, a.weights, a.candidate_model)]
                timing = rec / "clouds_wall_s.txt"  # the run's wall seconds, kept for a re-run that reuses it
                if not (rec / "fused.ply").exists():
                    t0 = time.time()
                    subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL)
                    timing.write_text(f"{time.time() - t0:.1f}\n")
                wall = float(timing.read_text()) if timing.exists() else float("nan")
                s = score_run(scene_dir, rec) | {"wall_s": wall}
                rows[m][f"{fam}_{seed}"] = s
                print(f"{m:18s} {fam:8s} {seed}  F {s['tau_0.005']['fscore']:.3f} / {s['tau_0.01']['fscore']:.3f}"
                      f"  depth {s['depth_within_1pct']:.3f}  {s['wall_s']:.0f} s", flush=True)
    report = {"config": {"size": SIZE, "views": VIEWS, "num_depth": NUM_DEPTH, "taus": TAUS, "families": fams,
                         "per_family": a.per_family, "weights": a.weights, "threads": a.threads},
              "rows": rows}
    print_table(report, models, fams)
    if a.json:
        tmp = Path(a.json).with_suffix(".tmp")
        tmp.write_text(json.dumps(report, indent=1))
        tmp.replace(a.json)
    return report


def print_table(report: dict, models: list[str], fams: list[str]) -> None:
    """One row per model: F at 0.5 % / 1 % per family (mean over its scenes), the mean, depth within 1 %, and
    the median wall seconds of a reconstruction."""
    print("\n| model | " + " | ".join(fams) + " | **mean F** | depth within 1 % | wall s per scene (median) |")
    print("|---|" + "---|" * (len(fams) + 3))
    for m in models:
        r = report["rows"][m]
        cells, f5, f10 = [], [], []
        for fam in fams:
            s = [v for k, v in r.items() if k.startswith(fam + "_")]
            a5 = float(np.mean([v["tau_0.005"]["fscore"] for v in s]))
            a10 = float(np.mean([v["tau_0.01"]["fscore"] for v in s]))
            f5.append(a5)
            f10.append(a10)
            cells.append(f"{a5:.3f} / {a10:.3f}")
        depth = float(np.mean([v["depth_within_1pct"] for v in r.values()]))
        wall = float(np.nanmedian([v["wall_s"] for v in r.values()]))
        mean = f"**{np.mean(f5):.3f} / {np.mean(f10):.3f}**"
        print(f"| {m} | " + " | ".join(cells) + f" | {mean} | {depth:.3f} | {wall:.0f} |")


if __name__ == "__main__":
    main()
