"""Temperature calibration of candidate weights against reference weights (issue #15), baked into a weights file.

The product's probability thresholds (``rmvsnet depth``'s filter, ``benchmarks/quality.py``'s 0.3) were tuned
for the shipped GRU weights. A fine-tuned checkpoint can find the same depths but state other probabilities
for them; dividing every score by a temperature T (Guo et al. 2017) changes no depth and rescales the
probabilities. T is chosen so that the candidate's precision curve over ``--thresholds`` (precision: the
fraction of the pixels at winner probability >= t whose depth is within 1 % of the range) matches the
reference weights' curve in least squares, on the tuning scenes only: seeds 40010-40014 (objects, walk,
wide, lowtex, repeat; 640x512, 5 views, D = 192, refs 1 and 3), as ``benchmarks/confidence.py`` sweeps
and caches them (full log-probability volumes: a re-run reads them). A 1-D search over T on the cached
volumes: the log-probabilities are the scores less a per-pixel constant, so the winner's share of
``softmax(log p / T)`` is its share of ``softmax(s / T)``. Held-out scenes and real photos are never read.

Writes OUT.pt (``rmvsnet.weights.save_weights``: the final score convolution scaled by 1 / T, its meta naming
the temperature, the reference, the scenes and the curves), then re-runs one tuning view through
``estimate_view_depth`` with it and checks that its winning planes are unchanged and its probabilities are the
predicted ones.

    python scripts/calibrate_weights.py training/finetune_gru_lr5e5/best.ckpt /tmp/calib_700.pt --threads 1

``--direction`` is the candidate's sweep (default ``both``, ``rmvsnet depth``'s), ``--reference-direction`` the
reference's (default the same): e.g. the shipped weights swept both ways calibrated to their own forward sweep,
whose probabilities the thresholds were tuned on.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "benchmarks"))
import confidence as C  # noqa: E402  (the tuning scenes and their cached volumes)
import quality as Q  # noqa: E402

THRESHOLDS = (0.1, 0.15, 0.2, 0.25, 0.3, 0.35, 0.4, 0.45, 0.5)
#: the temperatures searched (a log-spaced grid, then a golden-section search around its best point)
T_BOUNDS = (0.2, 5.0)


def winner_probability(z: np.ndarray, temperature: float) -> np.ndarray:
    """The winner's probability after temperature scaling: ``1 / sum_d exp(z_d / T)``.

    Args:
        z: (D, n) log-probabilities less each pixel's largest (<= 0, the winner's 0). temperature: T > 0.

    Example:
        >>> s = np.array([[2.0], [1.0], [0.0]])   # scores of 3 planes at one pixel
        >>> z = s - s.max(0)
        >>> p = np.exp(s / 0.5) / np.exp(s / 0.5).sum(0)
        >>> bool(np.isclose(winner_probability(z, 0.5)[0], p.max()))
        True
    """
    return 1.0 / np.exp(z / np.float32(temperature)).sum(0, dtype=np.float64)


class PooledViews:
    """The GT-valid pixels of several tuning views pooled: ``z`` (D, n) float32 log-probabilities less each
    pixel's largest, ``good`` (n,) whether the winner's depth is within 1 % of the range."""

    def __init__(self, views):
        zs, goods = [], []
        for v in views:
            logp = v.logp[:, v.valid].astype(np.float32)  # (D, n_view)
            zs.append(logp - logp.max(0))
            goods.append(v.good[v.valid])
        self.z = np.concatenate(zs, 1)
        self.good = np.concatenate(goods)

    def curve(self, temperature: float, thresholds=THRESHOLDS) -> tuple[np.ndarray, np.ndarray]:
        """(coverage, precision) per threshold: the fraction of the pixels at winner probability >= t, and the
        fraction of those within 1 % of the range."""
        p = winner_probability(self.z, temperature)
        cov = np.array([(p >= t).mean() for t in thresholds])
        prec = np.array([self.good[p >= t].mean() if (p >= t).any() else math.nan for t in thresholds])
        return cov, prec


def at_bound(T: float, bounds=T_BOUNDS) -> bool:
    """Whether a chosen T sits at an end of the search (within 1 %): then no temperature matched the curves, and
    the one found only says which way the candidate was off."""
    return not bounds[0] * 1.01 < T < bounds[1] / 1.01


def choose_temperature(pooled: PooledViews, target: np.ndarray, thresholds=THRESHOLDS,
                       bounds=T_BOUNDS) -> float:
    """The T in ``bounds`` whose precision curve is nearest ``target`` (least squares over ``thresholds``; a
    threshold no pixel reaches counts as precision 1): a 25-point log grid, then golden section on log T
    between the best point's neighbours."""

    def loss(log_t: float) -> float:
        prec = np.nan_to_num(pooled.curve(math.exp(log_t), thresholds)[1], nan=1.0)
        return float(((prec - target) ** 2).sum())

    grid = np.linspace(math.log(bounds[0]), math.log(bounds[1]), 25)
    losses = [loss(g) for g in grid]
    i = int(np.argmin(losses))
    lo, hi = grid[max(i - 1, 0)], grid[min(i + 1, len(grid) - 1)]
    g = (math.sqrt(5) - 1) / 2
    a, b = hi - g * (hi - lo), lo + g * (hi - lo)
    fa, fb = loss(a), loss(b)
    while hi - lo > 1e-3:
        if fa < fb:
            hi, b, fb = b, a, fa
            a = hi - g * (hi - lo)
            fa = loss(a)
        else:
            lo, a, fa = a, b, fb
            b = lo + g * (hi - lo)
            fb = loss(b)
    best = min([(losses[i], grid[i]), (fa, a), (fb, b)])
    return math.exp(best[1])


def source_meta(path: str) -> dict:
    """What the candidate file says of itself: an rmvsnet weights file's meta, a checkpoint's step and epoch."""
    from rmvsnet import weights as W

    obj = W.read_weights_file(path)
    if isinstance(obj, dict) and obj.get("format") == W.FORMAT:
        return dict(obj.get("meta") or {})
    if isinstance(obj, dict) and "state_dict" in obj:
        return {k: obj.get(k) for k in ("global_step", "epoch") if isinstance(obj.get(k), int)}
    return {}


def print_curves(rows: dict, thresholds) -> None:
    print("tuning scenes 40010-40014 (refs 1, 3): coverage / precision (within 1 % of the range) at winner "
          "probability >= t")
    print("| weights | " + " | ".join(f"t = {t:g}" for t in thresholds) + " |")
    print("|---|" + "---|" * len(thresholds))
    for name, (cov, prec) in rows.items():
        print(f"| {name} | " + " | ".join(f"{c:.3f} / {p:.3f}" for c, p in zip(cov, prec, strict=True)) + " |")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("candidate", help="checkpoint (.ckpt) or weights file (.pt) of a GRU or the authors' model")
    p.add_argument("out", help="the calibrated weights file to write (.pt)")
    p.add_argument("--reference", default="shipped",
                   help="weights whose precision curve is matched: 'shipped' (the shipped GRU weights, which the "
                        "product's thresholds were tuned for; the default), a name --weights takes, or a path")
    p.add_argument("--thresholds", default=",".join(f"{t:g}" for t in THRESHOLDS),
                   help="winner-probability thresholds of the curves (default 0.1 to 0.5 by 0.05)")
    p.add_argument("--refs", default="1,3", help="reference views of the tuning scenes (default 1,3)")
    p.add_argument("--cache", default=os.path.join(tempfile.gettempdir(), "rmvsnet_confidence"),
                   help="tuning scenes and volumes, shared with benchmarks/confidence.py (default: the temporary "
                        "folder)")
    p.add_argument("--threads", type=int, default=2, help="torch threads (default 2)")
    p.add_argument("--direction", choices=("both", "forward"), default="both",
                   help="the candidate's sweep (default both, rmvsnet depth's)")
    p.add_argument("--reference-direction", choices=("both", "forward"),
                   help="the reference's sweep (default: --direction)")
    p.add_argument("--regularizer", default="gru",
                   help="the candidate's regularizer, and the reference's unless --reference-regularizer "
                        "(default gru; spatial, wta, cnn3d: the ablations)")
    p.add_argument("--reference-regularizer",
                   help="the reference's regularizer when it differs (default: --regularizer), e.g. gru to match "
                        "a cnn3d candidate to the shipped GRU's curve when cnn3d's own shipped weights are too "
                        "poor a reference")
    a = p.parse_args(argv)
    os.environ.setdefault("RMVSNET_NATIVE", "0")  # the volumes are captured on the torch backend, as the lab's

    import torch

    from rmvsnet import weights as W
    from rmvsnet.errors import InputError
    from rmvsnet.pipeline.depth import DepthOptions, estimate_view_depth

    torch.set_num_threads(a.threads)
    try:
        thresholds = tuple(float(t) for t in a.thresholds.split(","))
        refs = [int(r) for r in a.refs.split(",")]
    except ValueError:
        p.error(f"--thresholds {a.thresholds!r} / --refs {a.refs!r}: expected comma lists of numbers")
    try:
        candidate = W.load_weights_option(a.regularizer, a.candidate)
        ref_reg = a.reference_regularizer or a.regularizer
        reference = (W.load_pretrained(ref_reg) if a.reference == "shipped"
                     else W.load_weights_option(ref_reg, a.reference))
        meta_in = source_meta(a.candidate)
    except InputError as e:
        print(f"calibrate_weights: error: {e}", file=sys.stderr)
        return 2
    out = Path(a.cache)
    t0 = time.time()
    scenes = C.tuning_scenes(out)
    ref_tag = (ref_reg if a.reference == "shipped" else "reference") + f"-{C.weights_digest(reference)}"
    cand_tag = f"candidate-{C.weights_digest(candidate)}"
    ref_dir = a.reference_direction or a.direction
    ref_views = PooledViews(C.tuning_views(reference, ref_tag, scenes, refs, out, ref_dir))
    cand_list = list(C.tuning_views(candidate, cand_tag, scenes, refs, out, a.direction))
    cand_views = PooledViews(cand_list)
    print(f"volumes read or computed ({(time.time() - t0) / 60:.1f} min)", flush=True)

    target = ref_views.curve(1.0, thresholds)
    before = cand_views.curve(1.0, thresholds)
    T = choose_temperature(cand_views, target[1], thresholds)
    after = cand_views.curve(T, thresholds)
    rms = {k: float(np.sqrt(np.nanmean((c[1] - target[1]) ** 2))) for k, c in (("before", before), ("after", after))}
    print_curves({f"reference ({a.reference})": target, "candidate": before, f"candidate, T = {T:.3f}": after},
                 thresholds)
    print(f"temperature T = {T:.4f} (scores x {1 / T:.4f}); precision curve rms difference from the reference "
          f"{rms['before']:.4f} -> {rms['after']:.4f}")
    if at_bound(T):
        print(f"calibrate_weights: error: T = {T:.4f} is at the search bound {T_BOUNDS}: no temperature brings the "
              "candidate's precision curve near the reference's (a reference far worse or better than the "
              "candidate? try --reference-regularizer gru); nothing written", file=sys.stderr)
        return 1

    calibrated = W.scale_scores(candidate, 1 / T)
    meta = {"temperature": T, "score_factor": 1 / T, "calibrated_from": os.fspath(a.candidate), "source": meta_in,
            "reference": (a.reference if a.reference != "shipped"
                          else f"shipped {ref_reg} (rmvsnet_{ref_reg}.pt)"),
            "direction": a.direction, "reference_direction": ref_dir,
            "chosen_on": {"seeds": list(C.TUNING), "families": list(C.TUNING.values()), "refs": refs,
                          "size": list(Q.SIZE), "views": Q.SCENE_VIEWS, "num_depth": Q.NUM_DEPTH},
            "criterion": "least squares between the precision curves (within 1 % of the range) at winner "
                         "probability >= each threshold",
            "thresholds": list(thresholds), "precision_reference": target[1].tolist(),
            "precision_before": before[1].tolist(), "precision_after": after[1].tolist(),
            "coverage_reference": target[0].tolist(), "coverage_before": before[0].tolist(),
            "coverage_after": after[0].tolist()}
    W.save_weights(a.out, calibrated, calibrated.regularizer_name, meta)

    # the written file through the product path: one tuning view, the winning planes unchanged (subplane=0: a
    # temperature moves the sub-plane depth, which weighs the winner's neighbours by their probabilities),
    # probabilities as predicted
    v = cand_list[0]
    model = W.load_weights_option(a.regularizer, a.out)
    vd = estimate_view_depth(scenes[v.seed], v.ref, model, DepthOptions(num_views=Q.SCENE_VIEWS, num_depth=Q.NUM_DEPTH,
                                                                         direction=a.direction, subplane=0))
    logp = v.logp.astype(np.float32)
    want = winner_probability((logp - logp.max(0)).reshape(logp.shape[0], -1), T).reshape(logp.shape[1:])
    same = float(np.mean(vd.depth == v.depth))
    err = float(np.abs(vd.prob - want).max())
    print(f"check: {a.out} on seed {v.seed} ref {v.ref} through estimate_view_depth: the same depth at {same:.5f} "
          f"of the pixels, |prob - predicted| <= {err:.4f} (the cached volume is float16)")
    if same < 0.999 or err > 0.01:
        print("calibrate_weights: error: the written weights do not reproduce the chosen calibration",
              file=sys.stderr)
        return 1
    print(f"wrote {a.out} ({calibrated.regularizer_name}, T = {T:.4f}; {(time.time() - t0) / 60:.1f} min)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
