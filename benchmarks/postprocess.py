"""Post-processing ablation (paper Table 3): refinement, photometric filter, geometric filter and
visibility fusion switched off one at a time, on held-out synthetic scenes, with the shipped weights.

    python benchmarks/postprocess.py --seeds 9200 --kinds ring --size 320x256
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import tempfile

import numpy as np

from rmvsnet.data.scene import Scene
from rmvsnet.data.synthetic import generate_scene
from rmvsnet.pipeline.depth import DepthOptions, run_depth
from rmvsnet.pipeline.evaluation import evaluate_clouds
from rmvsnet.pipeline.pointcloud import read_ply
from rmvsnet.pipeline.reconstruct import ReconstructOptions, fuse_scene
from rmvsnet.weights import load_pretrained

VARIANTS = {
    "full pipeline": {},
    "no refinement": {"refine": False},
    "no photometric filter": {"photometric_filter": False},
    "no geometric filter": {"geometric_filter": False},
    "no visibility fusion": {"visibility_fusion": False},
    "nothing (raw union of depth maps)": {"refine": False, "photometric_filter": False, "geometric_filter": False,
                                          "visibility_fusion": False},
}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--seeds", default="9200")
    p.add_argument("--kinds", default="ring")
    p.add_argument("--size", default="320x256")
    p.add_argument("--views", type=int, default=6)
    p.add_argument("--num-depth", type=int, default=96)
    p.add_argument("--work", default=os.path.join(tempfile.gettempdir(), "rmvsnet_postprocess"))
    a = p.parse_args()
    W, H = map(int, a.size.split("x"))
    model = load_pretrained("gru")
    rows = {k: [] for k in VARIANTS}
    for kind in a.kinds.split(","):
        for seed in map(int, a.seeds.split(",")):
            root = os.path.join(a.work, f"{kind}_{seed}")
            if not os.path.exists(os.path.join(root, "pair.txt")):
                generate_scene(root, seed=seed, num_views=a.views, size=(W, H), kind=kind, num_depth=a.num_depth)
            scene = Scene.from_folder(root)
            gt, _ = read_ply(os.path.join(root, "gt.ply"))
            tau = 0.005 * float(np.linalg.norm(gt.max(0) - gt.min(0)))
            for name, change in VARIANTS.items():
                refine = change.get("refine", True)
                dopts = DepthOptions(num_views=5, num_depth=a.num_depth, refine=refine)
                out = os.path.join(a.work, f"out_{kind}_{seed}_{'ref' if refine else 'noref'}")
                views = run_depth(scene, out, None, model, dopts, progress=False)
                ropts = ReconstructOptions(depth=dopts, **{k: v for k, v in change.items() if k != "refine"})
                if not refine:  # ignore refined maps of an earlier run in the same folder
                    ropts = dataclasses.replace(ropts, depth=dopts)
                cloud = fuse_scene(scene, out, views, ropts)
                pts = np.asarray(cloud.points)
                m = evaluate_clouds(pts, gt, tau=tau, max_dist=20 * tau) if len(pts) else None
                rows[name].append((m, len(pts)))
    print(f"\nheld-out synthetic scenes {a.kinds} seeds {a.seeds}, {W}x{H}, {a.views} views, D={a.num_depth}; "
          "tau = 0.5% of the GT diagonal, distances capped at 20 tau")
    print("| variant | points | accuracy | completeness | overall | precision | recall | F-score |")
    print("|---|---|---|---|---|---|---|---|")
    for name, rs in rows.items():
        ms = [m for m, _ in rs if m]
        f = {k: float(np.mean([m[k] for m in ms])) for k in ("accuracy", "completeness", "overall", "precision",
                                                               "recall", "fscore")}
        n = int(np.mean([c for _, c in rs]))
        print(f"| {name} | {n} | {f['accuracy']:.4f} | {f['completeness']:.4f} | {f['overall']:.4f} | "
              f"{f['precision']:.3f} | {f['recall']:.3f} | {f['fscore']:.3f} |")


if __name__ == "__main__":
    main()
