"""End-to-end reconstruction with the classical ZNCC sweep (no weights needed): outputs, resume."""

import shutil

import numpy as np
import pytest

from rmvsnet.cli import main
from rmvsnet.data.scene import Scene
from rmvsnet.data.synthetic import generate_scene
from rmvsnet.models import build_model
from rmvsnet.pipeline.depth import DepthOptions, run_depth
from rmvsnet.pipeline.pointcloud import read_ply
from rmvsnet.pipeline.reconstruct import ReconstructOptions, reconstruct


@pytest.fixture(scope="module")
def scene_dir(tmp_path_factory):
    root = tmp_path_factory.mktemp("rec") / "scene"
    generate_scene(root, seed=11, num_views=5, size=(128, 96), kind="ring", num_depth=32, gt_points=5000)
    return root


def _opts():
    return ReconstructOptions(depth=DepthOptions(num_views=4, num_depth=32, refine=False), prob_thresh=0.0,
                              min_consistent=2)


def test_reconstruct_writes_cloud_pictures_and_per_view_maps(scene_dir, tmp_path):
    out = tmp_path / "out"
    res = reconstruct(Scene.from_folder(scene_dir), out, build_model("zncc"), _opts(), progress=False)
    assert res.ply.exists() and res.picture.exists() and res.num_points > 100
    pts, cols = read_ply(res.ply)
    assert pts.shape == (res.num_points, 3) and np.isfinite(pts).all() and cols.shape == pts.shape
    for v in range(5):
        for suffix in ("_init.pfm", "_prob.pfm", "_init.png", "_prob.png"):
            assert (out / "depths" / f"{v:08d}{suffix}").exists()
    # the fused points lie near the GT surface: median distance well below the scene size
    gt, _ = read_ply(scene_dir / "gt.ply")
    from rmvsnet.pipeline.evaluation import nearest_distances

    d = nearest_distances(pts, gt)
    diag = np.linalg.norm(gt.max(0) - gt.min(0))
    assert np.median(d) < 0.02 * diag


def test_interrupted_run_resumes_to_the_same_cloud(scene_dir, tmp_path):
    scene = Scene.from_folder(scene_dir)
    model = build_model("zncc")
    full = tmp_path / "full"
    reconstruct(scene, full, model, _opts(), progress=False)
    # an interrupted run: two views done, a third view's write cut short (orphan temp file, no cam)
    part = tmp_path / "part"
    run_depth(scene, part, [0, 1], model, _opts().depth, progress=False)
    shutil.copy(full / "depths" / "00000002_init.pfm", part / "depths" / ".00000002_init.pfm.abcd.pfm")
    reconstruct(scene, part, model, _opts(), progress=False)
    assert (part / "fused.ply").read_bytes() == (full / "fused.ply").read_bytes()


def test_cli_depth_with_zncc_and_no_refine(scene_dir, tmp_path, capsys):
    out = tmp_path / "d"
    rc = main(["depth", str(scene_dir), "-o", str(out), "--ref", "0", "--views", "3", "--num-depth", "16",
               "--regularizer", "zncc", "--no-refine"])
    assert rc == 0
    assert (out / "depths" / "00000000_init.pfm").exists() and not (out / "depths" / "00000000_refined.pfm").exists()
    assert not (out / "depths" / "00000001_init.pfm").exists()
