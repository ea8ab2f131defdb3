"""Lab (issue #15): how should the GRU's two sweep directions be combined at inference?

The GRU is trained on both sweeps (d_min → d_max and back), each with its own cross-entropy. At inference one
sweep sees, at plane d, only the costs on one side of it. This lab takes each tuning view's full score volumes
of both sweeps (``RMVSNet.forward`` with both directions, on views loaded as ``estimate_view_depth`` loads them)
and scores, within 1 % of the depth range on the GT-valid pixels at 1/4 resolution:

* ``forward`` / ``backward``: one sweep's winner (``rmvsnet depth --direction forward|backward``);
* ``mean``: the winner of the mean of the two sweeps' log-probabilities per plane (the same winner as the
  mean of their scores: ``rmvsnet depth --direction both``, the default since this lab);
* ``confident``: per pixel, the winner of the sweep whose winner has the higher probability (two streaming
  sweeps, no plane kept);
* ``mean prob``: the winner of the mean of the two sweeps' probabilities.

Scenes: the tuning scenes seeds 40010-40014 (objects, walk, wide, lowtex, repeat; 640x512, 5 views, D = 192,
refs 1 and 3; never the held-out seeds >= 50000), as ``benchmarks/confidence.py`` generates and caches them.

    python benchmarks/directions.py --weights shipped --threads 1
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import confidence as C  # noqa: E402  (the tuning scenes and their cache)
import quality as Q  # noqa: E402  (model loading and the benchmark's sizes)

RULES = ("forward", "backward", "mean", "confident", "mean prob")


def both_volumes(model, scene, ref: int):
    """Log-probability volumes (2, D, h, w) float64 of the forward and backward sweeps of one reference view
    (:func:`confidence.sweep_scores`), with the view's (depth_min, depth_max)."""
    scores, vd = C.sweep_scores(model, scene, ref, Q.SCENE_VIEWS, ("forward", "backward"))
    return C.log_softmax(scores, 1), vd.depth_min, vd.depth_max


def winners(logp: np.ndarray) -> dict[str, np.ndarray]:
    """Each rule's winning plane (h, w) from the two sweeps' log-probabilities (2, D, h, w).

    Example:
        >>> lp = np.log(np.array([[0.5, 0.3, 0.2], [0.1, 0.45, 0.45]]))[:, :, None, None]
        >>> {k: int(v[0, 0]) for k, v in winners(lp).items()}
        {'forward': 0, 'backward': 1, 'mean': 1, 'confident': 0, 'mean prob': 1}
    """
    f, b = logp
    fi, bi = f.argmax(0), b.argmax(0)
    return {"forward": fi, "backward": bi, "mean": (f + b).argmax(0),
            "confident": np.where(f.max(0) >= b.max(0), fi, bi), "mean prob": (np.exp(f) + np.exp(b)).argmax(0)}


def main(argv: list[str] | None = None) -> dict:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--weights", default="shipped", help="GRU weights: 'shipped' or a .pt / Lightning .ckpt file")
    C.add_tuning_arguments(p)
    a = p.parse_args(argv)
    os.environ.setdefault("RMVSNET_NATIVE", "0")

    import torch

    from rmvsnet.geometry import depth_hypotheses
    from rmvsnet.pipeline.depth_eval import gt_at_resolution

    torch.set_num_threads(a.threads)
    model = Q.load_model("gru", None if a.weights == "shipped" else a.weights)
    scenes = C.tuning_scenes(Path(a.out))
    refs = [int(r) for r in a.refs.split(",")]
    t0 = time.time()
    per_family: dict[str, list[dict[str, float]]] = {}
    for seed, scene in scenes.items():
        for r in refs:
            logp, dmin, dmax = both_volumes(model, scene, r)
            planes = depth_hypotheses(dmin, dmax, logp.shape[1])[0].numpy()
            gt = gt_at_resolution(scene.load_view(r, num_depth=Q.NUM_DEPTH).depth, logp.shape[2:])
            valid = np.isfinite(gt) & (gt > 0)
            row = {k: float((np.abs(planes[ix] - gt)[valid] < 0.01 * (dmax - dmin)).mean())
                   for k, ix in winners(logp).items()}
            per_family.setdefault(C.TUNING[seed], []).append(row)
            print(f"seed {seed} ref {r}: " + ", ".join(f"{k} {v:.3f}" for k, v in row.items())
                  + f" ({(time.time() - t0) / 60:.1f} min)", flush=True)
    return C.rule_table(per_family, RULES, f"tuning scenes {list(C.TUNING)}, refs {refs}, 640x512, 5 views, "
                        f"D = {Q.NUM_DEPTH}: within 1 % of the range")


if __name__ == "__main__":
    main()
