"""Photos only → ``run_sfm`` (pycolmap, CPU) on generated scenes of several kinds: how many views register and
how close the cameras are to the ground truth. Position error: distance of each SfM centre, mapped by the
similarity that best maps the SfM camera centres onto the GT ones (``similarity_from_points``), to its GT
centre, over the spread (mean distance of the GT centres to their centroid). Rotation error: the angle of
R_gt (R_sfm G)ᵀ per view, G the least-squares global rotation (gauge-free). Prints a markdown table.

    python benchmarks/sfm_cameras.py --kinds objects,walk,wide,ring --views 8,30 --seeds 0 --size 640x512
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
from rmvsnet.data.synthetic import generate_scene
from rmvsnet.geometry import camera_centers, similarity_from_points
from rmvsnet.pipeline.sfm import run_sfm


def similarity_to_given(gt_dir: Path, sfm_dir: Path):
    """(s, R, t), each batched (1, …), mapping the SfM scene's frame onto the given cameras' frame (the
    similarity that best maps the SfM camera centres onto the given ones, views matched by photo name)."""
    names = json.loads((sfm_dir / "views.json").read_text())
    keys = sorted(names, key=int)
    stems = [names[k]["name"].rsplit(".", 1)[0] for k in keys]
    C_sfm = camera_centers(torch.from_numpy(np.stack(
        [read_cam(sfm_dir / "cams" / f"{int(k):08d}_cam.txt").extrinsic for k in keys])).double())
    C_gt = camera_centers(torch.from_numpy(np.stack(
        [read_cam(gt_dir / "cams" / f"{s}_cam.txt").extrinsic for s in stems])).double())
    return similarity_from_points(C_sfm[None], C_gt[None])


def camera_errors(gt_dir: Path, sfm_dir: Path) -> tuple[int, float, float]:
    """(views compared, max rotation error in degrees, max centre error / spread) after alignment."""
    names = json.loads((sfm_dir / "views.json").read_text())
    keys = sorted(names, key=int)
    stems = [names[k]["name"].rsplit(".", 1)[0] for k in keys]
    E_sfm = torch.from_numpy(np.stack([read_cam(sfm_dir / "cams" / f"{int(k):08d}_cam.txt").extrinsic
                                       for k in keys])).double()
    E_gt = torch.from_numpy(np.stack([read_cam(gt_dir / "cams" / f"{s}_cam.txt").extrinsic for s in stems])).double()
    return extrinsic_errors(E_sfm, E_gt)


def model_errors(gt_dir: Path, model_dir: Path) -> tuple[int, float, float]:
    """:func:`camera_errors` of a COLMAP model folder's registered photos (by name) against the GT cameras."""
    import pycolmap

    rec = pycolmap.Reconstruction(str(model_dir))
    ims = sorted((im for im in rec.images.values() if im.has_pose), key=lambda im: im.name)
    E_sfm = torch.from_numpy(np.stack([np.r_[im.cam_from_world().matrix(), [[0, 0, 0, 1]]] for im in ims])).double()
    E_gt = torch.from_numpy(np.stack([read_cam(gt_dir / "cams" / f"{im.name.rsplit('.', 1)[0]}_cam.txt").extrinsic
                                      for im in ims])).double()
    return extrinsic_errors(E_sfm, E_gt)


def extrinsic_errors(E_sfm: torch.Tensor, E_gt: torch.Tensor) -> tuple[int, float, float]:
    """(views, max rotation error in degrees, max centre error / spread) of world→camera extrinsics
    ``E_sfm`` against ``E_gt`` (both (V, 4, 4), float64), after the centres' similarity."""
    C_sfm, C_gt = camera_centers(E_sfm), camera_centers(E_gt)
    s, R, t = similarity_from_points(C_sfm[None], C_gt[None])
    spread = float((C_gt - C_gt.mean(0)).norm(dim=-1).mean())
    pos = float((s[0] * C_sfm @ R[0].T + t[0] - C_gt).norm(dim=-1).max()) / spread
    # rotations gauge-free: after the best global rotation G (R_gt ≈ R_sfm G, least squares over the views;
    # the centres' similarity pins the rotation poorly when they lie near a line or an arc)
    U, _, Vt = torch.linalg.svd((E_sfm[:, :3, :3].transpose(-1, -2) @ E_gt[:, :3, :3]).sum(0))
    G = U @ torch.diag(torch.tensor([1.0, 1.0, float(torch.det(U @ Vt))], dtype=U.dtype)) @ Vt
    dR = E_gt[:, :3, :3] @ (E_sfm[:, :3, :3] @ G).transpose(-1, -2)
    cos = ((dR.diagonal(dim1=-2, dim2=-1).sum(-1) - 1) / 2).clamp(-1, 1)
    return len(E_sfm), float(torch.rad2deg(torch.arccos(cos)).max()), pos


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--kinds", default="objects,walk,wide,ring")
    p.add_argument("--views", default="8", help="comma-separated view counts")
    p.add_argument("--seeds", default="0")
    p.add_argument("--size", default="640x512")
    p.add_argument("--matcher", default="auto", choices=("auto", "exhaustive", "sequential"))
    p.add_argument("--mapper", default="auto", choices=("auto", "global", "incremental"))
    p.add_argument("--fixed-principal-point", action="store_true", help="no final principal point refinement")
    p.add_argument("--shared-intrinsics", default="auto", choices=("auto", "yes", "no"))
    p.add_argument("--no-retry", action="store_true", help="no second mapping attempt with relaxed thresholds")
    p.add_argument("--no-polish", action="store_true",
                   help="no final triangulation of every verified match and robust bundle adjustment")
    p.add_argument("--candidates", action="store_true",
                   help="also print each candidate model's score and errors (the model choice against GT)")
    p.add_argument("--photo-check", default=None, choices=("off", "report", "choose"),
                   help="dense photo-consistency of the candidate models (default: run_sfm's); --candidates prints it")
    p.add_argument("--no-dense", action="store_true",
                   help="no dense photometric registration of the photos SfM leaves out")
    p.add_argument("--threads", type=int, default=-1,
                   help="COLMAP's threads (-1: all cores; the feature extraction only, unless --parallel)")
    p.add_argument("--parallel", action="store_true",
                   help="run_sfm(repeatable=False): matching and mapping on --threads too (runs differ)")
    p.add_argument("--work", default=os.path.join(tempfile.gettempdir(), "rmvsnet_sfm_cameras"))
    a = p.parse_args()
    W, H = map(int, a.size.split("x"))
    rows, choice = [], []
    for kind in a.kinds.split(","):
        for V in map(int, a.views.split(",")):
            for seed in map(int, a.seeds.split(",")):
                root = Path(a.work) / f"{kind}_{V}_{seed}_{W}x{H}"
                gt_dir = root / "scene"
                if not (gt_dir / "pair.txt").exists():
                    generate_scene(gt_dir, seed=seed, num_views=V, size=(W, H), kind=kind, gt_samples=2000)
                t0, c0 = time.time(), time.process_time()
                rep = run_sfm(gt_dir / "images", root / "colmap", root / "sfm_scene", matcher=a.matcher,
                              mapper=a.mapper, shared_intrinsics=a.shared_intrinsics, retry=not a.no_retry,
                              refine_principal_point=not a.fixed_principal_point,
                              num_threads=a.threads, keep_candidates=a.candidates, polish=not a.no_polish,
                              dense_registration=not a.no_dense, repeatable=not a.parallel,
                              progress=lambda _: None,
                              **({} if a.photo_check is None else {"photo_check": a.photo_check}))
                secs, cpu = time.time() - t0, time.process_time() - c0  # CPU: all of pycolmap's threads
                n, rot, pos = camera_errors(gt_dir, root / "sfm_scene")
                sig = max(rep.position_sigma.values(), default=float("nan"))
                rows.append((kind, V, seed, rep.num_registered, len(rep.conversion.views), rot, pos,
                             rep.reprojection_error, rep.mapper, secs, cpu,
                             rep.seconds["features"] + rep.seconds["matching"], sig))
                print(rows[-1], flush=True)
                for name, folder in rep.candidates.items():
                    cn, crot, cpos = model_errors(gt_dir, folder)
                    choice.append((kind, V, seed, name, rep.scores[name], rep.photo_scores.get(name),
                                   rep.photo_consistent.get(name), cn, crot, cpos, folder == rep.model_dir))
                if rep.densely_registered:
                    print("posed again: " + ", ".join(f"{n} ({rep.reposed_how.get(n, 'dense')})"
                                                      for n in rep.densely_registered)
                          + f" ({rep.seconds.get('dense', 0.0):.1f} s)", flush=True)
                if "probe" in rep.seconds:
                    print("leave-one-out: " + (", ".join(f"{n} moved ({100 * v:.2f} % apart)"
                                                         for n, v in rep.moved.items()) or "nothing moved")
                          + f" ({rep.seconds['probe']:.1f} s)", flush=True)
                for n in rep.unregistered:
                    print(f"not registered: {n}: {rep.reasons.get(n)}", flush=True)
                if rep.photo_scores:
                    print(f"photo check {rep.seconds.get('photo_check', 0.0):.1f} s for {len(rep.photo_scores)} "
                          f"candidates; {rep.consensus}", flush=True)
    print(f"\n{W}x{H}, matcher {a.matcher}, mapper {a.mapper}, shared intrinsics {a.shared_intrinsics}, "
          f"retry {'off' if a.no_retry else 'on'}, polish {'off' if a.no_polish else 'on'}, threads {a.threads}, "
          f"principal point {'fixed' if a.fixed_principal_point else 'refined'}")
    print("| kind | views | seed | registered | in scene | max rotation error (°) | max centre error / spread | "
          "reprojection (px) | model from | SfM wall s | SfM CPU s | features + matching wall s | "
          "largest position sigma / spread (1 px) |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    for kind, V, seed, reg, n, rot, pos, rep_err, used, secs, cpu, fm, sig in rows:
        print(f"| {kind} | {V} | {seed} | {reg}/{V} | {n} | {rot:.3f} | {100 * pos:.2f} % | {rep_err:.3f} | {used} | "
              f"{secs:.0f} | {cpu:.0f} | {fm:.0f} | {100 * sig:.1f} % |")

    if choice:
        pct = lambda x: "–" if x is None else f"{100 * x:.1f} %"  # noqa: E731
        print("\n| kind | views | seed | candidate | verified matches explained | densely matched | "
              "depths consistent | registered | max rotation error (°) | max centre error / spread | kept |")
        print("|---|---|---|---|---|---|---|---|---|---|---|")
        for kind, V, seed, name, score, photo, cons, n, rot, pos, kept in choice:
            print(f"| {kind} | {V} | {seed} | {name} | {100 * score:.1f} % | {pct(photo)} | {pct(cons)} | {n}/{V} | "
                  f"{rot:.3f} | {100 * pos:.2f} % | {'yes' if kept else ''} |")


if __name__ == "__main__":
    main()
