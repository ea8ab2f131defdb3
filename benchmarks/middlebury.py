"""Real images with ground truth: the Middlebury 2014 Motorcycle pair shipped by scikit-image, as a
two-view scene. Compares the shipped model, the classical ZNCC sweep and OpenCV's StereoSGBM.

    python benchmarks/middlebury.py --scale 0.5 --num-depth 128

Errors are in millimetres at the prediction's resolution (the network's 1/4; SGBM's disparity is
computed at the image resolution and sampled at the same pixel centres).
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time

import numpy as np

from rmvsnet.data.middlebury import MOTORCYCLE, motorcycle_scene
from rmvsnet.data.scene import Scene
from rmvsnet.pipeline.depth import DepthOptions
from rmvsnet.pipeline.depth_eval import evaluate_scene_depths, gt_at_resolution
from rmvsnet.pipeline.evaluation import depth_metrics
from rmvsnet.weights import load_pretrained


def sgbm_depth(scene: Scene, scale: float) -> np.ndarray:
    import cv2

    left = scene.load_view(0).image
    right = scene.load_view(1).image
    gl = (cv2.cvtColor((left * 255).astype(np.uint8), cv2.COLOR_RGB2GRAY))
    gr = (cv2.cvtColor((right * 255).astype(np.uint8), cv2.COLOR_RGB2GRAY))
    nd = int(np.ceil(280 * scale / 16)) * 16
    bs = 5
    sg = cv2.StereoSGBM_create(minDisparity=0, numDisparities=nd, blockSize=bs, P1=8 * bs * bs, P2=32 * bs * bs,
                               uniquenessRatio=10, speckleWindowSize=100, speckleRange=2, disp12MaxDiff=1,
                               mode=cv2.STEREO_SGBM_MODE_SGBM_3WAY)
    disp = sg.compute(gl, gr).astype(np.float64) / 16.0
    c = MOTORCYCLE
    K0, K1 = scene.load_view(0).K, scene.load_view(1).K
    doffs = K1[0, 2] - K0[0, 2]
    f = K0[0, 0]
    return np.where(disp > 0, f * c["baseline"] / (disp + doffs), 0.0).astype(np.float32)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--scale", type=float, default=0.5)
    p.add_argument("--num-depth", type=int, default=128)
    p.add_argument("--models", default="gru,zncc")
    p.add_argument("--refine", action="store_true")
    p.add_argument("--out", default=os.path.join(tempfile.gettempdir(), "rmvsnet_motorcycle"))
    a = p.parse_args()
    root = motorcycle_scene(a.out, scale=a.scale, num_depth=a.num_depth)
    scene = Scene.from_folder(root)
    opts = DepthOptions(num_views=2, num_depth=a.num_depth, refine=a.refine)
    rows = []
    for name in a.models.split(","):
        t = time.time()
        m = evaluate_scene_depths(scene, load_pretrained(name), opts, views=[0])[0]
        rows.append((name, m, time.time() - t))
    lv = scene.load_view(0, num_depth=a.num_depth)
    t = time.time()
    sg = sgbm_depth(scene, a.scale)
    h, w = lv.image.shape[0] // 4, lv.image.shape[1] // 4
    sg_q = gt_at_resolution(sg, (h, w))
    g = gt_at_resolution(lv.depth, (h, w))
    interval = (lv.depth_max - lv.depth_min) / (a.num_depth - 1)
    rows.append(("opencv-sgbm",
                 depth_metrics(sg_q, g, depth_interval=interval, depth_range=(lv.depth_min, lv.depth_max)),
                 time.time() - t))
    print(f"\nMiddlebury 2014 Motorcycle (skimage), scale {a.scale}: {lv.image.shape[1]}x{lv.image.shape[0]}, "
          f"D={a.num_depth} inverse depth over {lv.depth_min:.0f}-{lv.depth_max:.0f} mm, errors at {w}x{h}")
    print("| method | MAE (mm) | completeness | within 1% of range | within 2 intervals | s |")
    print("|---|---|---|---|---|---|")
    for name, m, sec in rows:
        print(f"| {name} | {m['mae']:.1f} | {m['completeness']:.3f} | {m['within_1pct_range']:.3f} | "
              f"{m['within_2_interval']:.3f} | {sec:.1f} |")


if __name__ == "__main__":
    main()
