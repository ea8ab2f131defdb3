"""Lab (issue #15): can inference alone close the gap to ``zncc`` + 0.10? Two untrained tricks on full volumes.

* **Sub-plane depth.** The engine writes the winning plane's depth. At D = 192 inverse planes the spacing at
  the far end is ``d_max / (d_min · 191)`` of the range (2.6 % for d_max / d_min = 5), more than the
  benchmark's 1 % threshold, so the winner's neighbours could place the depth between planes. Rules, on the
  log-probabilities of the winner ``i`` and its neighbours: ``parabola`` (the vertex of the parabola through
  planes i − 1, i, i + 1, clamped to ± 0.5 plane) and ``softK`` (the probability-weighted mean plane index
  over i ± K); a fractional index maps to depth linearly in 1/d, as the planes are spaced.
* **Two scales.** The same network on the images at half size (``DepthOptions(scale=0.5)``: 1/8 of the
  resolution, four times the context per feature pixel), its scores upsampled bilinearly and added, times
  λ, to the full-size log-probabilities before the winner is taken (``--scales``).

Scenes: the tuning scenes seeds 40010-40014 (640x512, 5 views, D = 192, refs 1 and 3), cached with
``benchmarks/confidence.py``; the ``gru`` volumes are those of its ``both`` sweep (the default), ``zncc``'s of its
single sweep. Within 1 % of the depth range on the GT-valid pixels at 1/4 resolution.

    python benchmarks/subplane.py --models gru,zncc --threads 1
    python benchmarks/subplane.py --models gru --scales --threads 1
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

SOFT = (1, 2, 3, 4, 6)
LAMBDAS = (0.0, 0.25, 0.5, 1.0, 2.0)


def parabola_offset(logp: np.ndarray, index: np.ndarray) -> np.ndarray:
    """Vertex offset (h, w) in planes, in [−0.5, 0.5], of the parabola through the log-probabilities (D, h, w)
    at ``index`` − 1, ``index``, ``index`` + 1; 0 at the volume's ends and where the three are not concave.

    Example:
        >>> lp = np.log(np.array([0.1, 0.5, 0.3, 0.1]))[:, None, None]
        >>> [round(float(parabola_offset(lp, np.array([[i]]))[0, 0]), 3) for i in (1, 0)]
        [0.259, 0.0]
    """
    D = logp.shape[0]
    at = lambda i: np.take_along_axis(logp, np.clip(i, 0, D - 1)[None], 0)[0]  # noqa: E731
    lo, mid, hi = at(index - 1), at(index), at(index + 1)
    curv = lo - 2 * mid + hi
    inside = (index > 0) & (index < D - 1) & (curv < 0)
    off = np.where(inside, 0.5 * (lo - hi) / np.where(inside, curv, -1.0), 0.0)
    return np.clip(off, -0.5, 0.5)


def soft_index(logp: np.ndarray, index: np.ndarray, k: int) -> np.ndarray:
    """Probability-weighted mean plane index (h, w) over ``index`` ± ``k`` (clipped at the ends).

    Example:
        >>> lp = np.log(np.array([0.1, 0.5, 0.3, 0.1]))[:, None, None]
        >>> round(float(soft_index(lp, np.array([[1]]), 1)[0, 0]), 3)  # (0.1·0 + 0.5·1 + 0.3·2) / 0.9
        1.222
    """
    planes = np.arange(logp.shape[0])[:, None, None]
    w = np.exp(logp.astype(np.float64)) * (np.abs(planes - index[None]) <= k)
    return (w * planes).sum(0) / w.sum(0)


def depth_at(planes: np.ndarray, frac: np.ndarray) -> np.ndarray:
    """Depth at fractional plane indices ``frac`` (h, w) of ascending ``planes`` (D,), in the planes' own spacing
    (:func:`rmvsnet.geometry.depth_at_index`).

    Example:
        >>> round(float(depth_at(np.array([1.0, 2.0]), np.array([0.5]))[0]), 4)  # 1 / mean(1, 1/2)
        1.3333
    """
    import torch

    from rmvsnet.geometry import depth_at_index

    return depth_at_index(torch.from_numpy(planes)[None], torch.from_numpy(np.asarray(frac, float))[None])[0].numpy()


def subplane_depths(logp: np.ndarray, planes: np.ndarray) -> dict[str, np.ndarray]:
    """Each rule's depth (h, w) from log-probabilities (D, h, w) over ``planes`` (D,)."""
    i = logp.argmax(0)
    out = {"winner": planes[i], "parabola": depth_at(planes, i + parabola_offset(logp, i))}
    out.update({f"soft{k}": depth_at(planes, soft_index(logp, i, k)) for k in SOFT})
    return out


def half_scale_scores(model, scene, ref: int, direction: str) -> np.ndarray:
    """Mean scores (D, h/2, w/2) float64 of the sweeps of ``direction`` on the view at half size
    (:func:`confidence.sweep_scores` with ``scale=0.5``)."""
    dirs = ("forward", "backward") if direction == "both" else (direction,)
    return C.sweep_scores(model, scene, ref, Q.SCENE_VIEWS, dirs, scale=0.5)[0].mean(0)


def main(argv: list[str] | None = None) -> dict:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--models", default="gru,zncc", help="comma-separated models (default gru,zncc)")
    p.add_argument("--scales", action="store_true", help="the two-scale rule instead of the sub-plane rules")
    C.add_tuning_arguments(p)
    a = p.parse_args(argv)
    os.environ.setdefault("RMVSNET_NATIVE", "0")

    import torch

    from rmvsnet.geometry import depth_hypotheses
    from rmvsnet.pipeline.depth_eval import gt_at_resolution

    torch.set_num_threads(a.threads)
    out = Path(a.out)
    scenes = C.tuning_scenes(out)
    refs = [int(r) for r in a.refs.split(",")]
    t0 = time.time()
    report = {}
    for name in a.models.split(","):
        model = Q.load_model(name, None)
        direction = "both" if name == "gru" else "forward"
        per_family: dict[str, list[dict[str, float]]] = {}
        for v in C.tuning_views(model, f"{name}-{C.weights_digest(model)}", scenes, refs, out, direction):
            z = C.TUNING[v.seed]
            logp = v.logp.astype(np.float64)
            dmin, dmax = _range(out, name, model, direction, v)
            planes = depth_hypotheses(dmin, dmax, logp.shape[0])[0].numpy()
            gt = gt_at_resolution(scenes[v.seed].load_view(v.ref, num_depth=Q.NUM_DEPTH).depth, logp.shape[1:])
            if a.scales:
                half = torch.from_numpy(half_scale_scores(model, scenes[v.seed], v.ref, direction))[None]
                up = torch.nn.functional.interpolate(half, size=logp.shape[1:], mode="bilinear", align_corners=False)
                up = torch.log_softmax(up[0], 0).numpy()
                depths = {f"λ={lam}": planes[(logp + lam * up).argmax(0)] for lam in LAMBDAS}
            else:
                depths = subplane_depths(logp, planes)
            row = {k: float((np.abs(d - gt) < 0.01 * (dmax - dmin))[v.valid].mean()) for k, d in depths.items()}
            per_family.setdefault(z, []).append(row)
            print(f"{name} seed {v.seed} ref {v.ref}: " + ", ".join(f"{k} {x:.3f}" for k, x in row.items())
                  + f" ({(time.time() - t0) / 60:.1f} min)", flush=True)
        rules = list(next(iter(per_family.values()))[0])
        report[name] = C.rule_table(per_family, rules, f"{name}: tuning scenes {list(C.TUNING)}, refs {refs}, "
                                    f"640x512, 5 views, D = {Q.NUM_DEPTH}: within 1 % of the range")
    return report


def _range(out: Path, name: str, model, direction: str, v) -> tuple[float, float]:
    """The view's (depth_min, depth_max) from its cached volume."""
    tag = f"{name}-{C.weights_digest(model)}" + ("" if direction == "forward" else f"-{direction}")
    z = np.load(out / "volumes" / f"{tag}_{v.seed}_{v.ref}.npz")
    return float(z["dmin"]), float(z["dmax"])


if __name__ == "__main__":
    main()
