"""``rmvsnet demo [-o OUT]``: synthetic scene → reconstruction with the shipped weights → metrics."""

from __future__ import annotations

import argparse
import json

from rmvsnet.cli._common import SEED
from rmvsnet.cli._engine import add_engine_arguments, engine_device


def add_parser(sub) -> None:
    p = sub.add_parser("demo", help="generate a synthetic scene, reconstruct it, evaluate against its GT")
    p.add_argument("-o", "--out", default="demo_out", help="output folder")
    p.add_argument("--seed", type=SEED, default=7, help="scene seed")
    p.add_argument("--kind", choices=("ring", "walk"), default="ring", help="scene kind (see rmvsnet synth --help)")
    p.add_argument("--weights", help="weights file, or a shipped network: 'authors-dtu', 'authors-synthetic' "
                   "(default: the shipped GRU weights)")
    p.add_argument("--no-refine", action="store_true", help="skip the variational refinement")
    p.add_argument("--json", action="store_true", help="print the metrics as one JSON line")
    add_engine_arguments(p)


def run(args: argparse.Namespace) -> int:
    engine_device(args)  # --device cuda without CUDA fails before the scene is generated
    from rmvsnet.pipeline.demo import DemoConfig, run_demo

    cfg = DemoConfig(seed=args.seed, kind=args.kind, refine=not args.no_refine, backend=args.backend,
                     device=args.device, direction=args.direction, subplane=args.subplane)
    r = run_demo(args.out, cfg, args.weights)
    c, d = r["cloud"], r["depth"]
    if args.json:
        print(json.dumps({**c, "depth": d, "ply": r["ply"]}))
        return 0
    print(f"\nrmvsnet demo: {r['scene']} reconstructed into {r['points']} points")
    print(f"  point cloud  : {r['ply']}  (picture {r['picture']})")
    print(f"  depth maps   : {r['depth_dir']}/*_init.png, *_prob.png, *_refined.png")
    print(f"  cloud vs GT  : accuracy {c['accuracy']:.4f}  completeness {c['completeness']:.4f}  "
          f"overall {c['overall']:.4f}  (scene units)")
    print(f"                 precision {c['precision']:.3f}  recall {c['recall']:.3f}  F-score {c['fscore']:.3f}"
          f"  at tau={r['tau']:.4f}")
    print("  depth vs GT  : " + "  ".join(f"{k} {v:.4f}" for k, v in d.items() if not k.startswith("n_")))
    return 0
