"""benchmarks/clouds.py (the end-to-end cloud benchmark): its held-out seeds and its scoring, on a generated
scene whose "reconstruction" is made from the scene's own ground truth, then perturbed by known amounts."""

from __future__ import annotations

import importlib.util
import shutil
import sys
from pathlib import Path

import numpy as np
import pytest

from rmvsnet.data.scene import Scene
from rmvsnet.data.synthetic import generate_scene
from rmvsnet.pipeline.depth import ViewDepth, write_view_depth
from rmvsnet.pipeline.pointcloud import read_ply, write_ply

REPO = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def clouds():
    sys.path.insert(0, str(REPO / "benchmarks"))
    spec = importlib.util.spec_from_file_location("clouds", REPO / "benchmarks" / "clouds.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_seeds_held_out_and_apart_from_the_depth_benchmark(clouds):
    quality = sys.modules["quality"]
    for fam in quality.FAMILIES:
        seeds = clouds.cloud_seeds(fam, 2)
        assert all(s >= 50000 for s in seeds)  # never trained or tuned on
        assert not set(seeds) & set(quality.family_seeds(fam, 10))
    every = [s for f in quality.FAMILIES for s in clouds.cloud_seeds(f, 10)]
    assert len(set(every)) == len(every)


def test_model_args(clouds):
    assert clouds.model_args("gru", None, "gru") == []
    assert clouds.model_args("authors-synthetic", None, "gru") == ["--weights", "authors-synthetic"]
    assert clouds.model_args("zncc", None, "gru") == ["--regularizer", "zncc"]
    assert clouds.model_args("candidate", "w.pt", "cnn3d") == ["--regularizer", "cnn3d", "--weights", "w.pt"]
    with pytest.raises(SystemExit):
        clouds.model_args("candidate", None, "gru")


def _fake_reconstruction(scene_dir: Path, rec: Path, scale: float) -> list[np.ndarray]:
    """Per-view GT depth at 1/4 resolution (sampled at the pixel centres, as the scorer does), times
    ``scale`` for view 0; the fused cloud is the GT cloud. Returns the written depth maps."""
    scene = Scene.from_folder(scene_dir)
    maps = []
    for v in range(len(scene)):
        view = scene.load_view(v)
        g = view.depth[2::4, 2::4].astype(np.float32)
        d = g * np.float32(scale if v == 0 else 1.0)
        write_view_depth(rec, ViewDepth(v, d, np.ones_like(d), view.K, view.E, view.depth_min, view.depth_max, 48,
                                        refined=d))
        maps.append(d)
    shutil.copy(scene_dir / "gt.ply", rec / "fused.ply")
    return maps


def test_score_run_against_independent_counts(clouds, tmp_path):
    scene_dir = generate_scene(tmp_path / "scene", seed=50061, num_views=3, size=(128, 96), kind="objects",
                               num_depth=48, gt_points=4000)
    rec = tmp_path / "rec"
    _fake_reconstruction(scene_dir, rec, scale=1.0)
    s = clouds.score_run(scene_dir, rec)
    for t in ("tau_0.005", "tau_0.01"):
        assert s[t]["precision"] == pytest.approx(1.0) and s[t]["recall"] == pytest.approx(1.0)
    assert s["depth_within_1pct"] == pytest.approx(1.0)

    # view 0's depth too far by a factor chosen so that the error, 0.0x d, is 1 % of the view's range at its
    # median depth: it fails beyond the median and passes before it; the other views are exact
    scene = Scene.from_folder(scene_dir)
    v0 = scene.load_view(0)
    g = v0.depth[2::4, 2::4].astype(np.float64)
    valid = np.isfinite(g) & (g > 0)
    scale = 1.0 + 0.01 * (v0.depth_max - v0.depth_min) / float(np.median(g[valid]))
    _fake_reconstruction(scene_dir, rec, scale=scale)
    d0 = (g.astype(np.float32) * np.float32(scale)).astype(np.float64)
    ok0 = (np.abs(d0 - g) < 0.01 * (v0.depth_max - v0.depth_min))[valid].mean()
    assert 0.2 < ok0 < 0.8  # the case tests something
    # the cloud: every other GT point, jittered; precision and recall by brute force (all pair distances)
    pts, _ = read_ply(scene_dir / "gt.ply")
    pts = pts.astype(np.float64)
    diag = float(np.linalg.norm(pts.max(0) - pts.min(0)))
    rng = np.random.default_rng(0)
    pred = pts[::2] + rng.normal(scale=0.006 * diag, size=pts[::2].shape)
    write_ply(rec / "fused.ply", pred)
    pred = read_ply(rec / "fused.ply")[0].astype(np.float64)  # as stored (float32)
    dist = np.sqrt(((pred[:, None, :] - pts[None, :, :]) ** 2).sum(-1))
    s = clouds.score_run(scene_dir, rec)
    assert s["depth_within_1pct"] == pytest.approx((ok0 + 2.0) / 3.0, abs=1e-9)
    assert s["points"] == len(pred)
    for t in (0.005, 0.01):
        prec = (dist.min(1) < t * diag).mean()
        rec_ = (dist.min(0) < t * diag).mean()
        assert 0.05 < prec < 0.999  # the jitter straddles the threshold
        assert s[f"tau_{t:g}"]["precision"] == pytest.approx(prec, abs=2e-3)
        assert s[f"tau_{t:g}"]["recall"] == pytest.approx(rec_, abs=2e-3)
        assert s[f"tau_{t:g}"]["fscore"] == pytest.approx(2 * prec * rec_ / (prec + rec_), abs=3e-3)
