"""Lab (issue #15): which per-pixel confidence is independent of the plane spacing the weights were trained at?

For the shipped GRU weights and a candidate checkpoint, computes each view's full probability volume (softmax
over all D planes of the non-streaming forward, ``RMVSNet.forward``; views loaded, turned and swept exactly as
``estimate_view_depth`` does) and compares three confidences of the winner-take-all depth:

* ``p0``: the winner's probability alone (what ``rmvsnet depth`` writes today);
* ``w1`` / ``w2``: the probability mass of the winner ± 1 / ± 2 planes (clipped at the volume's ends).

Scenes: the tuning scenes seeds 40010-40014 (objects, walk, wide, lowtex, repeat; 640x512, 5 views, D = 192,
refs 1 and 3), where GT gives a calibration curve per threshold: coverage (fraction of GT-valid pixels with
confidence >= t) and precision (fraction of the covered pixels within 1 % of the depth range); and the DTU
scan 65 photos (refs 0 and 5, 5 views, 640x480, D = 192 inverse depth on each view's range), as
``benchmarks/quality.py`` loads and scores them (mask coverage at confidence >= t, in-hull fraction).

    python benchmarks/confidence.py --weights training/finetune_gru_lr5e5/best.ckpt --threads 1

Volumes are cached in --out (float16 log-probabilities, named by a digest of the weights), so a re-run only
re-scores. ``scripts/calibrate_weights.py`` reads the tuning views through :func:`tuning_views` too.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import quality as Q  # noqa: E402  (the DTU loader, visual hull and mask scores of the quality benchmark)

TUNING = {40010: "objects", 40011: "walk", 40012: "wide", 40013: "lowtex", 40014: "repeat"}
WINDOWS = {"p0": 0, "w1": 1, "w2": 2}
THRESHOLDS = (0.05, 0.1, 0.15, 0.2, 0.25, 0.3, 0.35, 0.4, 0.45, 0.5, 0.6, 0.7, 0.8, 0.9)
#: the product's threshold today (winner probability): the precision it gives the shipped weights on the
#: tuning scenes is the one every confidence is matched to
BASE_THRESHOLD = 0.3


def window_mass(logp: np.ndarray, index: np.ndarray, k: int) -> np.ndarray:
    """Probability mass of the planes within ``k`` of ``index``, clipped at the volume's ends.

    Args:
        logp: (D, h, w) log-probabilities. index: (h, w) winning planes. k: planes each side.

    Example:
        >>> p = np.array([0.1, 0.2, 0.4, 0.3])[:, None, None]
        >>> [round(float(window_mass(np.log(p), np.array([[i]]), 1)[0, 0]), 3) for i in (0, 2, 3)]
        [0.3, 0.9, 0.7]
    """
    D = logp.shape[0]
    p = np.exp(logp.astype(np.float64))
    c = np.concatenate([np.zeros((1,) + p.shape[1:]), np.cumsum(p, 0)])  # (D + 1, h, w)
    lo = np.clip(index - k, 0, D)
    hi = np.clip(index + k + 1, 0, D)
    return np.take_along_axis(c, hi[None], 0)[0] - np.take_along_axis(c, lo[None], 0)[0]


def sweep_scores(model, scene, ref: int, num_views: int, directions=("forward",), scale: float = 1.0):
    """(scores (len(directions), D, h, w) float64 of each sweep direction's full volume, ViewDepth) of one
    reference view: ``estimate_view_depth`` (images resized by ``scale``) with the engine replaced by the
    full-volume forward; the view's depth/prob/index are the winner of the directions' mean scores (the
    engine's ``"both"`` for both)."""
    import torch

    import rmvsnet.pipeline.depth as PD

    got = {}

    def full_volumes(model_, imgs, K, E, hyp, opts, where):
        vols = model_.forward(imgs, K, E, hyp, tuple(directions)).double()  # (n, 1, D, h, w)
        got["scores"] = vols[:, 0].numpy()
        best, index = torch.log_softmax(vols.mean(0), 1).max(1)
        return {"depth": hyp[0][index], "prob": best.exp().to(hyp.dtype), "index": index}

    saved = PD._infer
    PD._infer = full_volumes
    try:
        vd = PD.estimate_view_depth(scene, ref, model, PD.DepthOptions(num_views=num_views, num_depth=Q.NUM_DEPTH,
                                                                       scale=scale))
    finally:
        PD._infer = saved
    return got["scores"], vd


def log_softmax(scores: np.ndarray, axis: int) -> np.ndarray:
    """float64 log-softmax of numpy scores along ``axis``."""
    m = scores.max(axis, keepdims=True)
    return scores - m - np.log(np.exp(scores - m).sum(axis, keepdims=True))


def capture_volumes(model, scene, ref: int, num_views: int, direction: str = "forward"):
    """(log-probability volume (D, h, w) float16, ViewDepth) of one reference view (:func:`sweep_scores`);
    ``direction`` ``"both"``: of the mean of the forward and backward volumes' scores, as the engine's
    ``"both"`` sweep."""
    scores, vd = sweep_scores(model, scene, ref, num_views, ("forward", "backward") if direction == "both"
                              else (direction,))
    return log_softmax(scores.mean(0), 0).astype(np.float16), vd


def confidences(logp: np.ndarray) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    index = logp.argmax(0)
    return index, {name: window_mass(logp, index, k) for name, k in WINDOWS.items()}


def weights_digest(model) -> str:
    """12 hex digits of the SHA-256 of a model's state (:func:`rmvsnet.pipeline.provenance.model_identity`): the
    key of its cached volumes, so that other weights never read them (the same weights from a checkpoint or a
    weights file share it)."""
    from rmvsnet.pipeline.provenance import model_identity

    return model_identity(model)["weights"][:12]


def add_tuning_arguments(p) -> None:
    """``--refs``, ``--out`` (the tuning scenes and volumes cache) and ``--threads`` of the tuning-scene labs
    (this one, ``directions.py``, ``subplane.py``)."""
    p.add_argument("--refs", default="1,3", help="reference views of the tuning scenes (default 1,3)")
    p.add_argument("--out", default=os.path.join(tempfile.gettempdir(), "rmvsnet_confidence"),
                   help="tuning scenes and volumes cache, shared by the tuning labs (default: the temporary folder)")
    p.add_argument("--threads", type=int, default=2, help="torch threads (default 2)")


def rule_table(per_family: dict, rules, title: str) -> dict:
    """Per family and over the families, the mean of each rule's figure over that family's views
    (``per_family``: family -> list of {rule: figure}); printed as a Markdown table under ``title``."""
    table = {f: {k: float(np.mean([r[k] for r in rows])) for k in rules} for f, rows in per_family.items()}
    table["mean"] = {k: float(np.mean([table[f][k] for f in per_family])) for k in rules}
    print(f"\n{title}\n")
    print("| rule | " + " | ".join(table) + " |")
    print("|---|" + "---|" * len(table))
    for k in rules:
        print(f"| {k} | " + " | ".join(f"{table[f][k]:.3f}" for f in table) + " |")
    return table


def tuning_scenes(out: Path) -> dict:
    """The tuning scenes by seed (:data:`TUNING`; 640x512, 5 views, D = 192), generated into ``out``/scenes once."""
    from rmvsnet.data.scene import Scene
    from rmvsnet.data.synthetic import generate_scene

    scenes = {}
    for seed, kind in TUNING.items():
        root = out / "scenes" / f"{kind}_{seed}_{Q.SIZE[0]}x{Q.SIZE[1]}_v{Q.SCENE_VIEWS}"
        if not (root / "pair.txt").exists():
            generate_scene(root, seed=seed, num_views=Q.SCENE_VIEWS, size=Q.SIZE, kind=kind, num_depth=Q.NUM_DEPTH)
        scenes[seed] = Scene.from_folder(root)
    return scenes


@dataclass
class TuningView:
    """One tuning view's full volume and GT: ``logp`` (D, h, w) float16 log-probabilities, ``depth`` (h, w) the
    winner's depth, ``valid`` (h, w) GT-valid pixels, ``good`` (h, w) the winner within 1 % of the range."""

    seed: int
    ref: int
    logp: np.ndarray
    depth: np.ndarray
    valid: np.ndarray
    good: np.ndarray


def tuning_views(model, tag: str, scenes: dict, refs, out: Path, direction: str = "forward"):
    """Yield a :class:`TuningView` per tuning scene and reference view, the volumes cached in
    ``out``/volumes as ``{tag}_{seed}_{ref}.npz`` (``tag`` names the weights: see :func:`weights_digest`;
    ``-both`` is added to it for the ``"both"`` sweep's volumes)."""
    from rmvsnet.pipeline.depth_eval import gt_at_resolution

    tag = tag if direction == "forward" else f"{tag}-{direction}"
    for seed, scene in scenes.items():
        for r in refs:
            logp, vd = cached(out / "volumes" / f"{tag}_{seed}_{r}.npz", lambda m=model, s=scene, r=r:
                              capture_volumes(m, s, r, Q.SCENE_VIEWS, direction))
            gt = gt_at_resolution(scene.load_view(r, num_depth=Q.NUM_DEPTH).depth, vd["depth"].shape)
            valid = np.isfinite(gt) & (gt > 0)
            good = np.abs(vd["depth"] - gt) < 0.01 * (vd["dmax"] - vd["dmin"])
            yield TuningView(seed, r, logp, vd["depth"], valid, good)


def main(argv: list[str] | None = None) -> dict:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--weights", required=True, help="candidate checkpoint (.pt or Lightning .ckpt) of the GRU")
    p.add_argument("--dtu", default=str(Q.DTU_DIR), help="DTU scan 65 scene folder (default: beside the repository)")
    add_tuning_arguments(p)
    p.add_argument("--json", help="write the curves here")
    a = p.parse_args(argv)
    os.environ.setdefault("RMVSNET_NATIVE", "0")

    import torch

    from rmvsnet.data.io import read_image
    from rmvsnet.data.scene import Scene
    from rmvsnet.pipeline.depth_eval import gt_at_resolution

    torch.set_num_threads(a.threads)
    out = Path(a.out)
    refs = [int(r) for r in a.refs.split(",")]
    if not (Path(a.dtu) / "pair.txt").exists():
        raise SystemExit(f"{a.dtu}: DTU scan 65 not found (pass --dtu)")
    dtu = Scene.from_folder(a.dtu)
    scenes = tuning_scenes(out)
    models = {"gru": None, "candidate": a.weights}
    t0 = time.time()
    report: dict = {"thresholds": list(THRESHOLDS), "models": {}}
    hulls: dict = {}
    for name, weights in models.items():
        model = Q.load_model(name, weights)
        tag = f"{name}-{weights_digest(model)}"
        # per confidence: counts over all tuning views (pixels pooled), per threshold
        tune = {c: {"n": 0, "cov": np.zeros(len(THRESHOLDS)), "good": np.zeros(len(THRESHOLDS))} for c in WINDOWS}
        dtu_rows = []
        spread = {"tuning": [], "dtu": []}  # per view: mean over its pixels of w1 / p0 and w2 / p0
        for v in tuning_views(model, tag, scenes, refs, out):
            _, conf = confidences(v.logp)
            spread["tuning"].append([float((conf[c] / conf["p0"]).mean()) for c in ("w1", "w2")])
            for c, x in conf.items():
                tune[c]["n"] += int(v.valid.sum())
                for i, t in enumerate(THRESHOLDS):
                    cov = v.valid & (x >= t)
                    tune[c]["cov"][i] += cov.sum()
                    tune[c]["good"][i] += (cov & v.good).sum()
            print(f"{name} seed {v.seed} ref {v.ref} done ({(time.time() - t0) / 60:.1f} min)", flush=True)
        for r in (0, 5):
            logp, vd = cached(out / "volumes" / f"{tag}_dtu_{r}.npz", lambda m=model, r=r:
                              capture_volumes(m, dtu, r, 5))
            if r not in hulls:
                ids = dtu.ids
                masks = [read_image(dtu.root / "masks" / f"{v:08d}.png")[..., 0] > 0.5 for v in ids]
                lvs = [dtu.load_view(v, with_depth=False) for v in ids]
                hulls[r] = Q.visual_hull_intervals(masks, [lv.K for lv in lvs], [lv.E for lv in lvs],
                                                   vd["dmin"], vd["dmax"], ids.index(r), vd["depth"].shape)
                hulls[r, "mask"] = gt_at_resolution(masks[ids.index(r)].astype(np.float32), vd["depth"].shape) > 0.5
            _, conf = confidences(logp)
            spread["dtu"].append([float((conf[c] / conf["p0"]).mean()) for c in ("w1", "w2")])
            row = {c: [Q.mask_scores(vd["depth"], v, hulls[r, "mask"], *hulls[r], threshold=t)["coverage"]
                       for t in THRESHOLDS] for c, v in conf.items()}
            row["in_hull"] = Q.mask_scores(vd["depth"], conf["p0"], hulls[r, "mask"], *hulls[r])["in_hull"]
            dtu_rows.append(row)
            print(f"{name} dtu ref {r} done ({(time.time() - t0) / 60:.1f} min)", flush=True)
        report["models"][name] = {
            "tuning": {c: {"coverage": (d["cov"] / d["n"]).tolist(),
                           "precision": np.divide(d["good"], np.maximum(d["cov"], 1)).tolist()}
                       for c, d in tune.items()},
            "dtu": {c: np.mean([row[c] for row in dtu_rows], 0).tolist() for c in WINDOWS}
            | {"in_hull": float(np.mean([row["in_hull"] for row in dtu_rows]))},
            "spread": {k: np.mean(v, 0).tolist() for k, v in spread.items()},
        }
        del model
    report["wall_s"] = time.time() - t0
    print_tables(report)
    if a.json:
        Path(a.json).write_text(json.dumps(report, indent=1) + "\n")
    return report


def cached(path: Path, compute):
    """The (log-probability volume, depth-map summary) of one view, from ``path`` or computed and stored."""
    if path.exists():
        z = np.load(path)
        return z["logp"], {"depth": z["depth"], "dmin": float(z["dmin"]), "dmax": float(z["dmax"])}
    logp, vd = compute()
    if not np.allclose(np.exp(logp.max(0).astype(np.float64)), vd.prob, atol=2e-3):  # a turned view would differ
        raise SystemExit(f"{path.name}: the volume's winner probability is not the depth map's")
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez(path, logp=logp, depth=vd.depth, dmin=vd.depth_min, dmax=vd.depth_max)
    return logp, {"depth": vd.depth, "dmin": vd.depth_min, "dmax": vd.depth_max}


def interp_threshold(thresholds, precision, target: float) -> float:
    """The threshold at which the (rising) precision curve reaches ``target``, linearly interpolated
    (NaN outside the curve)."""
    t, pr = np.asarray(thresholds, float), np.asarray(precision, float)
    for i in range(len(t) - 1):
        if (pr[i] - target) * (pr[i + 1] - target) <= 0 and pr[i] != pr[i + 1]:
            return float(t[i] + (target - pr[i]) * (t[i + 1] - t[i]) / (pr[i + 1] - pr[i]))
    return float("nan")


def at(thresholds, values, t: float) -> float:
    return float(np.interp(t, thresholds, values)) if t == t else float("nan")


def print_tables(report: dict) -> None:
    T = report["thresholds"]
    ms = report["models"]
    print("\ntuning scenes 40010-40014: coverage / precision (within 1 % of range among covered) per threshold")
    print("| model | confidence | " + " | ".join(f"{t:g}" for t in T) + " |")
    print("|" + "---|" * (len(T) + 2))
    for name, m in ms.items():
        for c, d in m["tuning"].items():
            cells = [f"{cv:.3f} / {pr:.3f}" for cv, pr in zip(d["coverage"], d["precision"], strict=True)]
            print(f"| {name} | {c} | " + " | ".join(cells) + " |")
    print("\nDTU scan 65 (refs 0, 5): mask coverage per threshold")
    print("| model | confidence | " + " | ".join(f"{t:g}" for t in T) + " |")
    print("|" + "---|" * (len(T) + 2))
    for name, m in ms.items():
        for c in WINDOWS:
            print(f"| {name} | {c} | " + " | ".join(f"{v:.3f}" for v in m["dtu"][c]) + " |")
    print("\nin hull: " + ", ".join(f"{name} {m['dtu']['in_hull']:.3f}" for name, m in ms.items()))
    print("mass shared with the neighbours, mean over each view's pixels of w1 / p0 and w2 / p0 (mean of views):")
    for name, m in ms.items():
        t, d = m["spread"]["tuning"], m["spread"]["dtu"]
        print(f"- {name}: tuning scenes {t[0]:.3f} / {t[1]:.3f}, DTU {d[0]:.3f} / {d[1]:.3f}")
    base = ms["gru"]["tuning"]["p0"]
    target = at(T, base["precision"], BASE_THRESHOLD)
    print(f"\nmatched precision: the shipped weights' tuning precision at p0 >= {BASE_THRESHOLD:g} is {target:.3f}")
    print("| confidence | threshold (shipped at that precision) | DTU coverage gru / candidate (same threshold) | "
          "candidate's threshold at that precision | DTU coverage candidate (own threshold) |")
    print("|---|---|---|---|---|")
    for c in WINDOWS:
        t_g = interp_threshold(T, ms["gru"]["tuning"][c]["precision"], target)
        t_c = interp_threshold(T, ms["candidate"]["tuning"][c]["precision"], target)
        g, cs = at(T, ms["gru"]["dtu"][c], t_g), at(T, ms["candidate"]["dtu"][c], t_g)
        co = at(T, ms["candidate"]["dtu"][c], t_c)
        print(f"| {c} | {t_g:.3f} | {g:.3f} / {cs:.3f} ({cs - g:+.3f}) | {t_c:.3f} | {co:.3f} ({co - g:+.3f}) |")
    print(f"\nwall time {report['wall_s'] / 60:.1f} min")


if __name__ == "__main__":
    main()
