"""Photos taken out of a good SfM model one at a time and posed again (``register_densely``: from their SIFT matches
with the model first, else densely): how far each new pose is from where SfM had it. Each photo's frame is
deregistered and its verified pairs are deleted in a copy of the database, as for a photo whose pairs all failed
verification; its putative matches stay. The model's points were triangulated with the photo's observations too
(COLMAP drops them from the tracks when the frame is deregistered), which favours the re-posing a little.
Prints a markdown table.

    python benchmarks/sfm_repose.py --kind wide --views 30 --seed 40020 --photos 0,1,7,15,28,29
"""

from __future__ import annotations

import argparse
import os
import shutil
import tempfile
from pathlib import Path

import numpy as np

from rmvsnet.data.synthetic import generate_scene
from rmvsnet.pipeline.sfm import run_sfm
from rmvsnet.pipeline.sfm_dense import register_densely


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--kind", default="wide")
    p.add_argument("--views", type=int, default=30)
    p.add_argument("--seed", type=int, default=40020)
    p.add_argument("--size", default="640x512")
    p.add_argument("--photos", default="0,1,7,15,28,29", help="indices of the photos taken out, one at a time")
    p.add_argument("--dense-only", action="store_true", help="the dense path alone (no SIFT pose)")
    p.add_argument("--threads", type=int, default=1, help="COLMAP's threads (1: repeatable)")
    p.add_argument("--work", default=os.path.join(tempfile.gettempdir(), "rmvsnet_sfm_repose"))
    a = p.parse_args()
    import pycolmap

    W, H = map(int, a.size.split("x"))
    root = Path(a.work) / f"{a.kind}_{a.views}_{a.seed}_{W}x{H}"
    gt_dir = root / "scene"
    if not (gt_dir / "pair.txt").exists():
        generate_scene(gt_dir, seed=a.seed, num_views=a.views, size=(W, H), kind=a.kind, gt_samples=2000)
    rep = run_sfm(gt_dir / "images", root / "colmap", root / "sfm_scene", num_threads=a.threads,
                  progress=lambda _: None)
    base = pycolmap.Reconstruction(str(rep.model_dir))
    ims = {im.name: im for im in base.images.values() if im.has_pose}
    C = np.stack([im.projection_center() for im in ims.values()])
    spread = float(np.linalg.norm(C - C.mean(0), axis=1).mean())
    rows = []
    for k in map(int, a.photos.split(",")):
        name = f"{k:08d}.png"
        if name not in ims:
            rows.append((name, "not in the model", "", "", ""))
            continue
        rec = pycolmap.Reconstruction(base)
        victim = rec.images[ims[name].image_id]
        E0 = victim.cam_from_world().matrix().copy()
        rec.deregister_frame(victim.frame_id)
        with tempfile.TemporaryDirectory() as tmp:
            db = Path(tmp) / "database.db"
            shutil.copyfile(root / "colmap" / "database.db", db)
            handle = pycolmap.Database.open(str(db))
            try:
                for other in ims.values():
                    if other.image_id != victim.image_id and handle.exists_two_view_geometry(victim.image_id,
                                                                                              other.image_id):
                        handle.delete_two_view_geometry(victim.image_id, other.image_id)
            finally:
                handle.close()
            res = register_densely(rec, db, root / "colmap" / "upright" if (root / "colmap" / "upright").is_dir()
                                   else gt_dir / "images", [name], progress=lambda _: None,
                                   sift=not a.dense_only)[name]
        if not res.accepted:
            rows.append((name, "refused", "", "", res.why))
            continue
        E1 = rec.images[victim.image_id].cam_from_world().matrix()
        angle = np.degrees(np.arccos(np.clip((np.trace(E1[:3, :3] @ E0[:3, :3].T) - 1) / 2, -1, 1)))
        c0, c1 = -E0[:3, :3].T @ E0[:3, 3], -E1[:3, :3].T @ E1[:3, 3]
        rows.append((name, res.method, f"{angle:.3f}", f"{100 * np.linalg.norm(c1 - c0) / spread:.2f} %",
                     "" if res.method != "SIFT" else f"σ {100 * res.sigma:.2f} %"))
        print(rows[-1], flush=True)
    print(f"\n{a.kind}, {a.views} views, seed {a.seed}, {W}x{H}; SfM registered {rep.num_registered}/{rep.num_images}")
    print("| photo | posed again by | rotation from SfM's pose (°) | centre from SfM's pose / spread | note |")
    print("|---|---|---|---|---|")
    for row in rows:
        print("| " + " | ".join(row) + " |")


if __name__ == "__main__":
    main()
