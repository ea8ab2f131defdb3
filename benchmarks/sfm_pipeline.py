"""Photos only → ``rmvsnet sfm`` (pycolmap, CPU) → ``rmvsnet reconstruct`` with the shipped GRU, against
the same reconstruction from the ground-truth cameras. The SfM cloud is brought into the GT frame by the
similarity that best maps the SfM camera centres onto the GT ones (``similarity_from_points``), then,
as Tanks and Temples' evaluation does, refined by scaled point-to-point ICP against the GT cloud
(Open3D, 3 τ correspondence distance; the "SfM cameras + ICP" rows). All clouds are evaluated the same
way (τ = 0.5 % of the GT diagonal, distances capped at 20 τ).

    python benchmarks/sfm_pipeline.py --seeds 0,3 --size 640x480 --views 8 --scale 0.5
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from rmvsnet.data.io import read_cam
from rmvsnet.data.scene import Scene
from rmvsnet.data.synthetic import generate_scene
from rmvsnet.geometry import camera_centers, similarity_from_points
from rmvsnet.pipeline.depth import DepthOptions
from rmvsnet.pipeline.evaluation import evaluate_clouds
from rmvsnet.pipeline.pointcloud import read_ply
from rmvsnet.pipeline.reconstruct import ReconstructOptions, reconstruct
from rmvsnet.pipeline.refine import RefinementConfig
from rmvsnet.pipeline.sfm import run_sfm
from rmvsnet.weights import load_pretrained


def _centres(scene_dir: Path, stems: list[str]) -> torch.Tensor:
    E = np.stack([read_cam(scene_dir / "cams" / f"{s}_cam.txt").extrinsic for s in stems])
    return camera_centers(torch.from_numpy(E).double())  # (V, 3)


def _icp(pts: np.ndarray, gt: np.ndarray, max_dist: float) -> np.ndarray:
    """Scaled point-to-point ICP of ``pts`` onto ``gt`` (Open3D), from the identity."""
    import open3d as o3d

    reg = o3d.pipelines.registration
    src, dst = o3d.geometry.PointCloud(), o3d.geometry.PointCloud()
    src.points, dst.points = o3d.utility.Vector3dVector(pts), o3d.utility.Vector3dVector(gt)
    res = reg.registration_icp(src, dst, max_dist, np.eye(4), reg.TransformationEstimationPointToPoint(True),
                               reg.ICPConvergenceCriteria(max_iteration=100))
    T = np.asarray(res.transformation)
    return pts @ T[:3, :3].T + T[:3, 3]


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--seeds", default="0,3")
    p.add_argument("--size", default="640x480")
    p.add_argument("--views", type=int, default=8)
    p.add_argument("--kind", default="ring")
    p.add_argument("--scale", type=float, default=0.5, help="image scale for reconstruct (both runs)")
    p.add_argument("--work", default=os.path.join(tempfile.gettempdir(), "rmvsnet_sfm_pipeline"))
    a = p.parse_args()
    W, H = map(int, a.size.split("x"))
    model = load_pretrained("gru")
    opts = ReconstructOptions(depth=DepthOptions(refine=True, scale=a.scale, refinement=RefinementConfig(upsample=2)))
    rows = []
    for seed in map(int, a.seeds.split(",")):
        root = Path(a.work) / f"{a.kind}_{seed}"
        gt_dir = root / "scene"
        if not (gt_dir / "pair.txt").exists():
            generate_scene(gt_dir, seed=seed, num_views=a.views, size=(W, H), kind=a.kind)
        gt, _ = read_ply(gt_dir / "gt.ply")
        tau = 0.005 * float(np.linalg.norm(gt.max(0) - gt.min(0)))
        t = time.time()
        run_sfm(gt_dir / "images", root / "colmap", root / "sfm_scene")
        t_sfm = time.time() - t
        names = json.loads((root / "sfm_scene" / "views.json").read_text())
        stems = [names[k]["name"].rsplit(".", 1)[0] for k in sorted(names, key=int)]
        C_sfm = _centres(root / "sfm_scene", [f"{int(k):08d}" for k in sorted(names, key=int)])
        C_gt = _centres(gt_dir, stems)
        s, R, tr = similarity_from_points(C_sfm[None], C_gt[None])
        spread = float((C_gt - C_gt.mean(0)).norm(dim=-1).mean())
        resid = float((s[0] * C_sfm @ R[0].T + tr[0] - C_gt).norm(dim=-1).max()) / spread
        for name, scene_dir in (("GT cameras", gt_dir), ("SfM cameras", root / "sfm_scene")):
            t = time.time()
            out = root / f"rec_{name.split()[0]}"
            res = reconstruct(Scene.from_folder(scene_dir), out, model, opts, progress=False)
            secs = time.time() - t
            pts, _ = read_ply(res.ply)
            is_sfm = name.startswith("SfM")
            if is_sfm:
                pts = (s[0] * torch.from_numpy(pts).double() @ R[0].T + tr[0]).numpy()
            m = evaluate_clouds(pts, gt, tau=tau, max_dist=20 * tau)
            rows.append((seed, name, len(pts), m, secs, resid if is_sfm else 0.0, t_sfm if is_sfm else 0.0))
            if is_sfm:
                pts = _icp(pts, gt, 3 * tau)
                m = evaluate_clouds(pts, gt, tau=tau, max_dist=20 * tau)
                rows.append((seed, name + " + ICP", len(pts), m, secs, resid, t_sfm))
    print(f"\n{a.kind} scenes {a.seeds}, {W}x{H}, {a.views} views, reconstruct at scale {a.scale} (defaults); "
          "tau = 0.5% of the GT diagonal, distances capped at 20 tau")
    print("| seed | cameras | points | accuracy | completeness | overall | precision | recall | F-score | "
          "centre residual / spread | SfM s | reconstruct s |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    for seed, name, n, m, secs, resid, t_sfm in rows:
        print(f"| {seed} | {name} | {n} | {m['accuracy']:.4f} | {m['completeness']:.4f} | {m['overall']:.4f} | "
              f"{m['precision']:.3f} | {m['recall']:.3f} | {m['fscore']:.3f} | "
              f"{resid:.4f} | {t_sfm:.1f} | {secs:.1f} |")


if __name__ == "__main__":
    main()
