"""What resume's provenance costs (issue #19): hashing the model's weights, each view's image and cam files,
and checking the records of a finished run, against the depth computation itself.

    PYTHONPATH=. python benchmarks/provenance_cost.py [--size 640x512] [--views 6] [--regularizer gru]

Prints one table: seconds (wall) per stage for one ``rmvsnet depth`` run and for its re-run, where every
view is reused.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path


def main() -> None:
    from rmvsnet.cli.synth import parse_size
    from rmvsnet.data.scene import Scene
    from rmvsnet.data.synthetic import generate_scene
    from rmvsnet.pipeline.depth import DepthOptions, recorded_outputs, run_depth
    from rmvsnet.pipeline.provenance import model_identity, plan_view, view_identity
    from rmvsnet.weights import load_weights_option

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", default="640x512")
    ap.add_argument("--views", type=int, default=6)
    ap.add_argument("--num-depth", type=int, default=32)
    ap.add_argument("--regularizer", default="gru")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        root = generate_scene(Path(tmp) / "scene", seed=3, num_views=args.views, size=parse_size(args.size),
                              kind="ring", num_depth=args.num_depth, gt_points=1000)
        scene = Scene.from_folder(root)
        model = load_weights_option(args.regularizer)
        opts = DepthOptions(num_views=5, num_depth=args.num_depth, refine=False)
        out = Path(tmp) / "out"
        t = time.perf_counter()
        run_depth(scene, out, None, model, opts, progress=False)
        first = time.perf_counter() - t
        t = time.perf_counter()
        mid = model_identity(model)
        t_model = time.perf_counter() - t
        t = time.perf_counter()
        ids = {r: view_identity(scene, r, mid, opts, {}) for r in scene.ids}
        t_inputs = time.perf_counter() - t
        t = time.perf_counter()
        plans = [plan_view(out, r, ids[r], recorded_outputs(out, r, False)) for r in scene.ids]
        t_plan = time.perf_counter() - t
        assert all(p.reuse for p in plans)
        t = time.perf_counter()
        run_depth(scene, out, None, model, opts, progress=False)
        rerun = time.perf_counter() - t
    print(f"{args.size}, {args.views} views, D={args.num_depth}, {args.regularizer}, no refinement (wall s)")
    print("| stage | s |\n|---|---|")
    for name, s in [("first run (compute + write + records)", first), ("hash the weights", t_model),
                    (f"hash images + cams ({args.views} views, each with its sources)", t_inputs),
                    ("check the records and outputs' hashes", t_plan), ("re-run, every view reused", rerun)]:
        print(f"| {name} | {s:.3f} |")


if __name__ == "__main__":
    main()
