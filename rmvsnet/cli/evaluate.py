"""``rmvsnet evaluate PRED.ply GT.ply``: accuracy / completeness / overall (DTU-style) and precision /
recall / F-score (Tanks-and-Temples-style), optionally per-view depth-map metrics; or one of the
benchmarks' official protocols: ``--dtu ROOT --scan N``, ``--tanks SCENE_DIR``, ``--eth3d PROJECT``."""

from __future__ import annotations

import argparse
import json
import math

from rmvsnet.cli._common import SEED, NumberList, int_range, positive_float
from rmvsnet.cli._engine import add_engine_arguments, engine_device
from rmvsnet.errors import InputError

CLOUD_KEYS = ("fscore", "precision", "recall", "accuracy", "completeness", "overall")

EPILOG = (
    "Protocols (the ground truth comes from the benchmark's files; GT.ply is then not given). "
    "--dtu ROOT --scan N: DTU's MATLAB evaluation: greedy 0.2 mm thinning of the prediction (order fixed by --seed), "
    "observation mask ROOT/ObsMask/ObsMask{N}_10.mat for accuracy, ground plane ROOT/ObsMask/Plane{N}.mat for "
    "completeness, GT ROOT/Points/stl/stl{N:03d}_total.ply, distances of 20 mm or more excluded; JSON keys: "
    "protocol, scan, accuracy, completeness, overall (mm), accuracy_median, completeness_median, n_pred, "
    "n_pred_reduced, n_pred_in_mask, n_pred_used, n_gt, n_gt_above_plane, n_gt_used, min_spacing, max_dist, seed. "
    "--tanks SCENE_DIR [--trajectory PRED.log]: Tanks and Temples: trajectory pre-registration against "
    "NAME_COLMAP_SfM.log mapped by NAME_trans.txt (without --trajectory the prediction is taken to be in the "
    "reference COLMAP frame), three ICP stages, crop NAME.json, voxel tau/2, precision/recall/F at the scene's tau "
    "(--tau overrides); JSON keys: protocol, scene, tau, precision, recall, fscore, n_pred, n_gt, transform (4x4 "
    "prediction to GT), registration_inliers. "
    "--eth3d PROJECT: ETH3D: PROJECT is scan_alignment.mlp or a scene folder holding dslr_scan_eval/; accuracy "
    "(with the scans' free-space reasoning), completeness and F1 at --tolerances, averaged over 1 cm voxels; JSON "
    "keys: protocol, tolerances, accuracy, completeness, f1 (lists, one per tolerance), n_pred, n_gt, voxel. "
    "Without a protocol the JSON keys are fscore, precision, recall, accuracy, completeness, overall, tau, n_pred, "
    "n_gt, n_pred_used, n_gt_used, downsample, max_dist (and depth with --depths).")


def add_parser(sub) -> None:
    from rmvsnet.pipeline.evaluation.eth3d import ETH3D_TOLERANCES

    p = sub.add_parser(
        "evaluate", help="compare a point cloud (and depth maps) with ground truth",
        description="Point-cloud metrics: accuracy = mean distance prediction->GT, completeness = mean GT->prediction "
        "(each over distances below --max-dist), overall = their mean; precision / recall = fraction of distances "
        "below tau each way, F = 2PR/(P+R). For the benchmarks' official protocols use --dtu, --tanks or --eth3d. "
        "With --depths and --scene, also per-view depth-map metrics.", epilog=EPILOG)
    p.add_argument("pred", metavar="PRED.ply", help="predicted point cloud")
    p.add_argument("gt", metavar="GT.ply", nargs="?", default=None,
                   help="ground-truth point cloud (not with --dtu/--tanks/--eth3d, whose files hold it)")
    p.add_argument("--tau", type=positive_float, default=None,
                   help="precision/recall distance threshold (left out: 0.5%% of the GT bounding-box diagonal; "
                        "with --tanks: the scene's tau)")
    p.add_argument("--downsample", type=positive_float, default=None,
                   help="voxel size to downsample the prediction to (left out: no downsampling)")
    p.add_argument("--max-dist", type=positive_float, default=None,
                   help="leave distances at or above this out of accuracy/completeness (left out: none; --dtu: 20 mm)")
    proto = p.add_mutually_exclusive_group()
    proto.add_argument("--dtu", metavar="ROOT", default=None,
                       help="DTU's official protocol; ROOT holds Points/stl and ObsMask; needs --scan")
    proto.add_argument("--tanks", metavar="SCENE_DIR", default=None,
                       help="Tanks and Temples' protocol; SCENE_DIR holds NAME.ply, NAME.json, NAME_trans.txt, "
                            "NAME_COLMAP_SfM.log (NAME: the folder's name or --name)")
    proto.add_argument("--eth3d", metavar="PROJECT", default=None,
                       help="ETH3D's protocol; scan_alignment.mlp or a scene folder holding dslr_scan_eval/")
    p.add_argument("--scan", type=int_range(0, 100_000), default=None, help="DTU scan number (with --dtu)")
    p.add_argument("--seed", type=SEED, default=0, help="seed of the DTU thinning order")
    p.add_argument("--trajectory", default=None, metavar="PRED.log",
                   help="the prediction's camera trajectory (with --tanks; left out: the prediction is in the "
                        "scene's reference COLMAP frame)")
    p.add_argument("--name", default=None, help="Tanks and Temples scene name (with --tanks; left out: SCENE_DIR's)")
    p.add_argument("--tolerances", type=NumberList(positive_float), default=None,
                   help="ETH3D tolerances in metres, comma-separated (with --eth3d; left out: "
                        + ",".join(f"{t:g}" for t in ETH3D_TOLERANCES) + ")")
    p.add_argument("--json", action="store_true", help="also print one JSON line (the last line of stdout)")
    p.add_argument("--depths", default=None, metavar="OUT/depths",
                   help="depth folder of a run ({id:08d}_refined.pfm or _init.pfm); needs --scene")
    p.add_argument("--scene", default=None, help="scene folder with ground-truth depths/{id:08d}.pfm")
    add_engine_arguments(p, backend=False)


def _clean(x):
    """NaN → None so the JSON line is valid JSON."""
    if isinstance(x, dict):
        return {str(k): _clean(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_clean(v) for v in x]
    if isinstance(x, float) and not math.isfinite(x):
        return None
    return x


def _fmt(v) -> str:
    if isinstance(v, float):
        return "n/a" if not math.isfinite(v) else f"{v:.6g}"
    return str(v)


def _check_options(args: argparse.Namespace) -> str | None:
    protocol = "dtu" if args.dtu else "tanks" if args.tanks else "eth3d" if args.eth3d else None
    if protocol is None:
        if args.gt is None:
            raise InputError("give GT.ply, or a benchmark protocol: --dtu ROOT --scan N, --tanks SCENE_DIR or "
                             "--eth3d PROJECT")
        if args.scan is not None or args.trajectory is not None or args.name is not None:
            raise InputError("--scan goes with --dtu, --trajectory and --name with --tanks")
        if args.tolerances is not None:
            raise InputError("--tolerances goes with --eth3d")
        return None
    if args.gt is not None:
        raise InputError(f"--{protocol} reads the ground truth from the benchmark's files; leave out GT.ply "
                         f"({args.gt})")
    if protocol == "dtu" and args.scan is None:
        raise InputError("--dtu needs --scan N (the scan number, e.g. --scan 9)")
    if protocol != "dtu" and args.scan is not None:
        raise InputError("--scan goes with --dtu")
    if protocol != "tanks" and (args.trajectory is not None or args.name is not None):
        raise InputError("--trajectory and --name go with --tanks")
    if protocol != "eth3d" and args.tolerances is not None:
        raise InputError("--tolerances goes with --eth3d")
    if protocol != "dtu" and args.max_dist is not None:
        raise InputError("--max-dist applies to the default comparison and --dtu")
    if args.downsample is not None or (protocol != "tanks" and args.tau is not None):
        raise InputError(f"--{protocol} fixes its own downsampling and thresholds; leave out --downsample"
                         + ("" if protocol == "tanks" else " and --tau"))
    return protocol


def _run_dtu(args, read_ply) -> dict:
    from rmvsnet.data.benchmarks import dtu_files, read_dtu_obsmask, read_dtu_plane
    from rmvsnet.pipeline.evaluation.dtu import DTU_MAX_DIST, evaluate_dtu

    files = dtu_files(args.dtu, args.scan)
    obs, plane = read_dtu_obsmask(files.obsmask), read_dtu_plane(files.plane)
    pred, _ = read_ply(args.pred)
    gt, _ = read_ply(files.gt)
    max_dist = DTU_MAX_DIST if args.max_dist is None else args.max_dist
    r = evaluate_dtu(pred, gt, obs, plane, max_dist=max_dist, seed=args.seed)
    print(f"DTU scan {args.scan}: prediction {args.pred} ({r['n_pred']} points, {r['n_pred_reduced']} after 0.2 mm "
          f"thinning, {r['n_pred_in_mask']} in the observation mask) vs {files.gt} ({r['n_gt']} points, "
          f"{r['n_gt_above_plane']} above the ground plane); distances >= {max_dist:g} mm excluded")
    for k in ("accuracy", "completeness", "overall", "accuracy_median", "completeness_median"):
        print(f"  {k:<20} {_fmt(r[k])} mm")
    return {"protocol": "dtu", "scan": args.scan, **r}


def _run_tanks(args, read_ply) -> dict:
    import numpy as np

    from rmvsnet.data.benchmarks import (
        read_alignment,
        read_crop_volume,
        read_frame_mapping,
        read_trajectory_log,
        tanks_files,
    )
    from rmvsnet.pipeline.evaluation.tanks import TANKS_TAU, evaluate_tanks, refine_alignment, trajectory_transform

    files = tanks_files(args.tanks, args.name)
    tau = args.tau if args.tau is not None else TANKS_TAU.get(files.name)
    if tau is None:
        raise InputError(f"no official tau for scene {files.name!r} (known: {', '.join(TANKS_TAU)}); give --tau")
    alignment = read_alignment(files.alignment)
    volume = read_crop_volume(files.crop)
    if args.trajectory is not None:
        mapping = read_frame_mapping(files.mapping) if files.mapping is not None else None
        init, inliers = trajectory_transform(read_trajectory_log(args.trajectory),
                                             read_trajectory_log(files.reference_log), alignment, mapping)
    else:
        init, inliers = alignment, None
    pred, _ = read_ply(args.pred)
    gt, _ = read_ply(files.gt)
    T = refine_alignment(pred, gt, init, volume, tau)
    r = evaluate_tanks(pred, gt, volume, tau, T)
    how = "the reference COLMAP frame" if inliers is None else f"trajectory registration ({inliers} inlier cameras)"
    print(f"Tanks and Temples {files.name}: prediction {args.pred} vs {files.gt}, tau {tau:g}; start: {how}, then "
          f"3 ICP stages; {r['n_pred']} / {r['n_gt']} points after crop and tau/2 voxels")
    for k in ("precision", "recall", "fscore"):
        print(f"  {k:<13} {_fmt(r[k])}")
    return {"protocol": "tanks", "scene": files.name, **r, "transform": np.asarray(T).tolist(),
            "registration_inliers": inliers}


def _run_eth3d(args, read_ply) -> dict:
    from rmvsnet.data.benchmarks import eth3d_project, read_meshlab_project
    from rmvsnet.pipeline.evaluation.eth3d import ETH3D_TOLERANCES, evaluate_eth3d

    project = eth3d_project(args.eth3d)
    scans = [(read_ply(path)[0], T) for path, T in read_meshlab_project(project)]
    pred, _ = read_ply(args.pred)
    r = evaluate_eth3d(pred, scans, ETH3D_TOLERANCES if args.tolerances is None else args.tolerances)
    print(f"ETH3D {project}: prediction {args.pred} ({r['n_pred']} points) vs {len(scans)} scans ({r['n_gt']} points)")
    print("  " + "tolerance".ljust(12) + "accuracy".rjust(12) + "completeness".rjust(14) + "f1".rjust(10))
    for t, a, c, f in zip(r["tolerances"], r["accuracy"], r["completeness"], r["f1"], strict=True):
        print("  " + f"{t:g}".ljust(12) + _fmt(a).rjust(12) + _fmt(c).rjust(14) + _fmt(f).rjust(10))
    return {"protocol": "eth3d", **r}


def _run_default(args, read_ply) -> dict:
    from rmvsnet.pipeline.evaluation import default_tau, evaluate_clouds, min_voxel_size

    downsample, max_dist = args.downsample, args.max_dist
    pred, _ = read_ply(args.pred)
    gt, _ = read_ply(args.gt)
    if downsample is not None and downsample < min_voxel_size(pred):
        raise InputError(f"--downsample {downsample:g} is too small for this cloud (at most 2^30 voxels per axis); "
                         f"expected --downsample >= {min_voxel_size(pred):.3g}", args.pred)
    tau = args.tau
    if tau is None:
        try:
            tau = default_tau(gt)
        except InputError:
            raise InputError(f"the {len(gt)} ground-truth point(s) span a bounding box of zero size, so the default "
                             "tau (0.5% of its diagonal) is 0; expected points spread over the scene, or give --tau",
                             args.gt) from None
    cloud = evaluate_clouds(pred, gt, tau=tau, downsample=downsample, max_dist=max_dist)
    if max_dist is not None and min(cloud["n_pred_used"], cloud["n_gt_used"]) == 0:
        raise InputError(f"no distance between the clouds lies below --max-dist {max_dist:g}, so accuracy and "
                         "completeness are undefined; expected a --max-dist above the clouds' spacing", args.pred)
    result = {k: cloud[k] for k in CLOUD_KEYS}
    result.update({k: cloud[k] for k in cloud if k not in CLOUD_KEYS})
    result["downsample"], result["max_dist"] = downsample, max_dist
    print(f"prediction {args.pred} ({cloud['n_pred']} points) vs ground truth {args.gt} ({cloud['n_gt']} points)")
    print(f"tau {tau:.6g}" + ("" if args.tau is not None else " (0.5% of the GT bounding-box diagonal)")
          + f", downsample {downsample}, max_dist {max_dist}")
    for k in CLOUD_KEYS:
        print(f"  {k:<13} {_fmt(cloud[k])}")
    return result


def run(args: argparse.Namespace) -> int:
    from rmvsnet.pipeline.evaluation import evaluate_depth_folder
    from rmvsnet.pipeline.pointcloud import read_ply

    engine_device(args)  # the distances run on the CPU (open3d's KD-tree); a --device cuda without CUDA still fails
    if (args.depths is None) != (args.scene is None):
        raise InputError("--depths and --scene go together (the run's depth folder and the scene with GT depths)")
    protocol = _check_options(args)
    runner = {None: _run_default, "dtu": _run_dtu, "tanks": _run_tanks, "eth3d": _run_eth3d}[protocol]
    try:
        result = runner(args, read_ply)
    except InputError as e:  # the metrics' checks know the clouds, not their files: name them
        if e.path is not None:
            raise
        raise InputError(f"{e.message} (comparing with {args.gt or args.dtu or args.tanks or args.eth3d})",
                         args.pred) from None
    if args.depths is not None:
        depth = evaluate_depth_folder(args.depths, args.scene)
        result["depth"] = depth
        keys = list(depth["mean"])
        missing = f", missing {depth['missing']}" if depth["missing"] else ""
        print(f"depth maps: {len(depth['views'])} views{missing}")
        print("  " + "view".ljust(6) + "".join(k[:18].rjust(19) for k in keys))
        for v, m in depth["views"].items():
            print("  " + str(v).ljust(6) + "".join(_fmt(m[k]).rjust(19) for k in keys))
        print("  " + "mean".ljust(6) + "".join(_fmt(depth["mean"][k]).rjust(19) for k in keys))
    if args.json:
        print(json.dumps(_clean(result)))
    return 0
