"""Network ablation on held-out synthetic scenes (paper Fig. 6 / Table 2 ordering): gru, spatial,
wta, zncc (and cnn3d), by scene family. Prints a markdown table.

    python benchmarks/ablation.py --models gru,spatial,wta,zncc --seeds 9100,9101 --kinds ring,walk

Seeds 9100+ are never used in training (rmvsnet/configs/synthetic.yaml trains on 1000+, validates on 9000+).
Learned models use the shipped weights (rmvsnet/weights/) or --weights-dir/rmvsnet_{name}.pt.
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time

import torch

from rmvsnet.data.scene import Scene
from rmvsnet.data.synthetic import generate_scene
from rmvsnet.pipeline.depth import DepthOptions
from rmvsnet.pipeline.depth_eval import evaluate_scene_depths, mean_metrics
from rmvsnet.weights import load_pretrained


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--models", default="gru,spatial,wta,zncc")
    p.add_argument("--seeds", default="9100,9101")
    p.add_argument("--kinds", default="ring,walk")
    p.add_argument("--size", default="160x128")
    p.add_argument("--views", type=int, default=6, help="views per generated scene")
    p.add_argument("--num-views", type=int, default=5, help="views per reference in inference")
    p.add_argument("--num-depth", type=int, default=48)
    p.add_argument("--weights-dir")
    p.add_argument("--scenes-dir", default=os.path.join(tempfile.gettempdir(), "rmvsnet_ablation_scenes"))
    p.add_argument("--threads", type=int, default=2)
    a = p.parse_args()
    torch.set_num_threads(a.threads)
    W, H = map(int, a.size.split("x"))
    opts = DepthOptions(num_views=a.num_views, num_depth=a.num_depth, refine=False)
    rows = []
    for kind in a.kinds.split(","):
        scenes = []
        for seed in map(int, a.seeds.split(",")):
            root = os.path.join(a.scenes_dir, f"{kind}_{seed}_{W}x{H}_v{a.views}")
            if not os.path.exists(os.path.join(root, "pair.txt")):
                generate_scene(root, seed=seed, num_views=a.views, size=(W, H), kind=kind, num_depth=a.num_depth)
            scenes.append(Scene.from_folder(root))
        for name in a.models.split(","):
            path = os.path.join(a.weights_dir, f"rmvsnet_{name}.pt") if a.weights_dir and name != "zncc" else None
            try:
                model = load_pretrained(name, path)
            except Exception as e:  # no weights for this variant
                print(f"skip {name}: {e}")
                continue
            t = time.time()
            per_view = [m for s in scenes for m in evaluate_scene_depths(s, model, opts)]
            m = mean_metrics(per_view)
            rows.append((kind, name, m, (time.time() - t) / len(per_view)))
    print(f"\nheld-out synthetic scenes, seeds {a.seeds}, {W}x{H}, {a.num_views} views, D={a.num_depth} inverse depth, "
          "no refinement; depth at 1/4 resolution")
    print("| family | model | within 1% of range | within 2 intervals | MAE (scene units) | s/view |")
    print("|---|---|---|---|---|---|")
    for kind, name, m, sec in rows:
        print(f"| {kind} | {name} | {m['within_1pct_range']:.3f} | {m['within_2_interval']:.3f} | {m['mae']:.4f} | "
              f"{sec:.2f} |")


if __name__ == "__main__":
    main()
