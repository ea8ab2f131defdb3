"""``rmvsnet evaluate PRED.ply GT.ply``: accuracy / completeness / overall (DTU) and precision /
recall / F-score (Tanks and Temples), optionally per-view depth-map metrics."""

from __future__ import annotations

import argparse
import json
import math

from rmvsnet.cli._engine import add_engine_arguments, engine_device
from rmvsnet.errors import InputError

CLOUD_KEYS = ("fscore", "precision", "recall", "accuracy", "completeness", "overall")


def _positive(s: str) -> float:
    try:
        v = float(s)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {s!r}") from None
    if not (v > 0 and math.isfinite(v)):
        raise argparse.ArgumentTypeError(f"expected a positive number, got {s!r}")
    return v


def add_parser(sub) -> None:
    p = sub.add_parser(
        "evaluate", help="compare a point cloud (and depth maps) with ground truth",
        description="Point-cloud metrics: accuracy = mean distance prediction->GT, completeness = mean GT->prediction "
        "(each over distances below --max-dist), overall = their mean (DTU); precision / recall = fraction of "
        "distances below tau each way, F = 2PR/(P+R) (Tanks and Temples). DTU settings: --dtu "
        "(= --downsample 0.2 --max-dist 20, in mm). With --depths and --scene, also per-view depth-map metrics.")
    p.add_argument("pred", metavar="PRED.ply", help="predicted point cloud")
    p.add_argument("gt", metavar="GT.ply", help="ground-truth point cloud")
    p.add_argument("--tau", type=_positive, default=None,
                   help="precision/recall distance threshold (default: 0.5%% of the GT bounding-box diagonal)")
    p.add_argument("--downsample", type=_positive, default=None,
                   help="voxel size to downsample the prediction to (DTU: 0.2 mm)")
    p.add_argument("--max-dist", type=_positive, default=None,
                   help="leave distances at or above this out of accuracy/completeness (DTU: 20 mm)")
    p.add_argument("--dtu", action="store_true", help="DTU conventions: --downsample 0.2 --max-dist 20 unless given")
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


def run(args: argparse.Namespace) -> int:
    from rmvsnet.pipeline.evaluation import (
        DTU_DOWNSAMPLE,
        DTU_MAX_DIST,
        default_tau,
        evaluate_clouds,
        evaluate_depth_folder,
    )
    from rmvsnet.pipeline.pointcloud import read_ply

    engine_device(args)  # the distances run on the CPU (open3d's KD-tree); a --device cuda without CUDA still fails
    if (args.depths is None) != (args.scene is None):
        raise InputError("--depths and --scene go together (the run's depth folder and the scene with GT depths)")
    downsample, max_dist = args.downsample, args.max_dist
    if args.dtu:
        downsample = DTU_DOWNSAMPLE if downsample is None else downsample
        max_dist = DTU_MAX_DIST if max_dist is None else max_dist
    pred, _ = read_ply(args.pred)
    gt, _ = read_ply(args.gt)
    tau = args.tau if args.tau is not None else default_tau(gt)
    cloud = evaluate_clouds(pred, gt, tau=tau, downsample=downsample, max_dist=max_dist)
    result = {k: cloud[k] for k in CLOUD_KEYS}
    result.update({k: cloud[k] for k in cloud if k not in CLOUD_KEYS})
    result["downsample"], result["max_dist"] = downsample, max_dist

    print(f"prediction {args.pred} ({cloud['n_pred']} points) vs ground truth {args.gt} ({cloud['n_gt']} points)")
    print(f"tau {tau:.6g}" + ("" if args.tau is not None else " (0.5% of the GT bounding-box diagonal)")
          + f", downsample {downsample}, max_dist {max_dist}")
    for k in CLOUD_KEYS:
        print(f"  {k:<13} {_fmt(cloud[k])}")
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
