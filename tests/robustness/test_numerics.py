"""Numerics at the edges: no NaN reaches an output, textureless regions get a low probability
rather than confident garbage, non-finite ground truth means "no ground truth", cameras without parallax
and weights that overflow float32 fail instead of giving plausible maps."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from _robustness_corpus import assert_user_error, copy_scene, run_cli, template_scene
from PIL import Image

from rmvsnet.data.io import read_cam, read_pfm, write_pfm

NUM_DEPTH = 16
WINDOW = 7  # the ZNCC window of the zncc regularizer (rmvsnet.models.ZNCCSweep default)
FEATURE_SCALE = 4  # outputs are at 1/4 of the image resolution


@pytest.fixture(scope="module")
def template(tmp_path_factory) -> Path:
    return template_scene(tmp_path_factory)


@pytest.fixture(scope="module")
def flat_run(template, tmp_path_factory):
    """The reference image's left half painted one colour (textureless), then depth for view 0."""
    base = tmp_path_factory.mktemp("flat")
    scene = copy_scene(template, base / "scene")
    p = scene / "images" / "00000000.png"
    a = np.asarray(Image.open(p).convert("RGB")).copy()
    half = a.shape[1] // 2
    a[:, :half] = np.round(a[:, :half].reshape(-1, 3).mean(0)).astype(np.uint8)
    Image.fromarray(a).save(p)
    out = base / "out"
    from rmvsnet.cli import main

    assert main(["depth", str(scene), "-o", str(out), "--regularizer", "zncc", "--no-refine",
                 "--num-depth", str(NUM_DEPTH), "--ref", "0"]) == 0
    return scene, out, half // FEATURE_SCALE


def test_textureless_region_gets_low_probability(flat_run):
    _, out, flat_cols = flat_run
    prob = read_pfm(out / "depths" / "00000000_prob.pfm")
    r = WINDOW // 2
    # pixels whose whole ZNCC window lies in the flat half, away from the image border (zero padding)
    flat = prob[1:-1, 1 : flat_cols - r]
    textured = prob[1:-1, flat_cols + r + 1 :]
    assert flat.size >= 20 and textured.size >= 20
    # a flat window correlates with nothing: a flat distribution over the D planes, prob ~ 1/D
    assert np.median(flat) == pytest.approx(1 / NUM_DEPTH, rel=0.25)
    assert flat.max() < 2.0 / NUM_DEPTH
    assert np.median(textured) > 2 * np.median(flat)


def test_no_nan_reaches_an_output(flat_run):
    scene, out, _ = flat_run
    cam = read_cam(scene / "cams" / "00000000_cam.txt")
    depth = read_pfm(out / "depths" / "00000000_init.pfm")
    prob = read_pfm(out / "depths" / "00000000_prob.pfm")
    assert np.isfinite(depth).all() and np.isfinite(prob).all()
    assert ((prob >= 0) & (prob <= 1)).all()
    valid = depth > 0
    assert valid.any()
    assert (depth[valid] >= cam.depth_min * (1 - 1e-6)).all() and (depth[valid] <= cam.depth_max * (1 + 1e-6)).all()
    out_cam = read_cam(out / "cams" / "00000000_cam.txt")
    assert np.isfinite(out_cam.intrinsic).all() and np.isfinite(out_cam.extrinsic).all()


def _tiny_ply(path: Path) -> Path:
    pts = np.random.default_rng(0).random((20, 3))
    head = f"ply\nformat ascii 1.0\nelement vertex {len(pts)}\nproperty float x\nproperty float y\n" \
           "property float z\nend_header\n"
    path.write_text(head + "".join(f"{x} {y} {z}\n" for x, y, z in pts))
    return path


def test_non_finite_ground_truth_means_no_ground_truth(flat_run, tmp_path, capsys):
    """NaN / inf in a GT depth PFM: the metrics equal those with 0 (no GT) at those pixels, and are finite."""
    scene, out, _ = flat_run
    gt_path = scene / "depths" / "00000000.pfm"
    gt = read_pfm(gt_path)
    bad = np.zeros(gt.shape, bool)
    bad[::3, ::2] = True
    results = []
    for fill in (np.nan, np.inf, -np.inf, 0.0):
        g = gt.copy()
        g[bad] = fill
        write_pfm(gt_path, g)
        ply = _tiny_ply(tmp_path / "c.ply")
        rc, stdout, err = run_cli(capsys, ["evaluate", ply, ply, "--tau", "0.1", "--json", "--depths", out / "depths",
                                           "--scene", scene])
        assert rc == 0, err
        results.append(json.loads(stdout.strip().splitlines()[-1])["depth"]["views"]["0"])
    write_pfm(gt_path, gt)
    assert all(r == results[-1] for r in results[:-1]), results
    assert all(v is not None and np.isfinite(v) for v in results[-1].values() if isinstance(v, float)), results[-1]


def _rectified_pair(root: Path, baseline: float, f: float = 50.0, depth_range=(2.0, 4.0)) -> Path:
    """Two views 64x48, identity rotations, the second shifted by ``baseline`` along x: a point at depth d
    moves by f·baseline/d px between them, so the depth range spans f·baseline·(1/d_min − 1/d_max) px."""
    from rmvsnet.data.io import CamFile, write_cam, write_image, write_pair

    K = np.array([[f, 0, 31.5], [0, f, 23.5], [0, 0, 1]])
    img = np.random.default_rng(0).random((48, 64, 3))
    for v, cx in enumerate((0.0, baseline)):
        E = np.eye(4)
        E[0, 3] = -cx  # world -> camera of a camera centred at (cx, 0, 0)
        write_cam(root / "cams" / f"{v:08d}_cam.txt", CamFile(E, K, depth_range[0], depth_max=depth_range[1]))
        write_image(root / "images" / f"{v:08d}.png", img)
    write_pair(root / "pair.txt", {0: [(1, 1.0)], 1: [(0, 1.0)]})
    return root


@pytest.mark.parametrize("span_px", [0.9, 1.1])
def test_a_depth_range_without_parallax_is_refused(tmp_path, span_px):
    """The parallax check against the closed form: the depth range must span >= 1 px between the views."""
    from rmvsnet.data.scene import MIN_DISPARITY_PX, Scene
    from rmvsnet.errors import InputError

    f, (d0, d1) = 50.0, (2.0, 4.0)
    scene = _rectified_pair(tmp_path / "s", span_px / (f * (1 / d0 - 1 / d1)), f, (d0, d1))
    if span_px >= MIN_DISPARITY_PX:
        assert len(Scene.from_folder(scene)) == 2
        return
    with pytest.raises(InputError, match=rf"at most {span_px:g} px in its source views \(1\): no parallax") as e:
        Scene.from_folder(scene)
    assert e.value.path == str(scene / "cams" / "00000000_cam.txt")


def test_weights_that_overflow_float32_fail_instead_of_writing_maps(template, tmp_path, capsys):
    """Finite weights ×1e20 overflow inside the network: NaN probabilities. They used to be written as 0
    (and depth = d_min everywhere) with exit code 0; now the view fails, naming it, and nothing is written."""
    import torch

    from rmvsnet.weights import load_pretrained, save_weights

    model = load_pretrained("wta")
    with torch.no_grad():
        for p in model.parameters():
            p.mul_(1e20)
    w = tmp_path / "huge.pt"
    save_weights(w, model, "wta")
    out = tmp_path / "out"
    rc, _, err = run_cli(capsys, ["depth", template, "-o", out, "--regularizer", "wta", "--weights", w,
                                  "--no-refine", "--num-depth", "8", "--ref", "1"])
    line = assert_user_error(rc, err, template / "images" / "00000001.png", out, match="non-finite")
    assert "view 1's" in line
    assert not (out / "cams" / "00000001_cam.txt").exists()
