"""The classical ZNCC plane sweep recovers the depth of textured synthetic scenes."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F
from _compare import assert_same_winner
from _engine_agree import assert_close
from _rigs import subplane_depth

from rmvsnet.data import Scene, synthetic
from rmvsnet.geometry import depth_hypotheses, nearest_hypothesis_index
from rmvsnet.models import ZNCCSweep, build_model

NUM_DEPTH = 32
MAX_INTERVALS = 2  # "correct" = within two depth intervals of the ground truth


def _fraction_within(out, gt_depth, depth_min, depth_max, num_depth, inverse):
    """Fraction of valid pixels whose winning plane is within MAX_INTERVALS of the GT's nearest plane;
    at a reduced scale the GT is the block mean over blocks that are entirely surface."""
    gt, full = gt_depth, gt_depth > 0
    size = out["index"].shape[-2:]
    if gt.shape[-2:] != size:
        full = F.interpolate(full.double()[:, None], size=size, mode="area")[:, 0] > 1 - 1e-9
        gt = F.interpolate(gt[:, None], size=size, mode="area")[:, 0]
    idx, ok = nearest_hypothesis_index(gt, depth_min, depth_max, num_depth, inverse=inverse)
    ok &= full
    err = (out["index"] - idx).abs()
    return float((err[ok] <= MAX_INTERVALS).double().mean()), int(ok.sum())


@pytest.mark.parametrize("scale", [1.0, 0.25])
def test_zncc_sweep_recovers_plane_depth(plane_scene, scale):
    s = plane_scene
    depths = depth_hypotheses(s.depth_min, s.depth_max, NUM_DEPTH, inverse=False)
    sweep = ZNCCSweep(scale=scale)
    out = sweep.infer(s.images, s.K, s.E, depths)
    expect = (1, round(64 * scale), round(80 * scale))
    assert out["depth"].shape == out["prob"].shape == out["index"].shape == expect
    frac, n = _fraction_within(out, s.depth, s.depth_min, s.depth_max, NUM_DEPTH, inverse=False)
    assert n > 0.9 * expect[1] * expect[2]
    assert frac > 0.9, frac
    assert bool(((out["prob"] >= 0) & (out["prob"] <= 1)).all())
    # negative control: with the source cameras swapped the sweep must do clearly worse
    E_wrong = s.E[:, [0, 2, 3, 1]]
    bad, _ = _fraction_within(sweep.infer(s.images, s.K, E_wrong, depths), s.depth, s.depth_min, s.depth_max,
                              NUM_DEPTH, inverse=False)
    assert bad < frac - 0.3, (bad, frac)


def test_zncc_streaming_equals_volume_and_chunks(plane_scene):
    s = plane_scene
    depths = depth_hypotheses(s.depth_min, s.depth_max, 10)
    sweep = build_model("zncc", scale=0.5)
    vol = sweep(s.images, s.K, s.E, depths)[0]  # (B, D, h, w)
    prob, index = torch.softmax(vol, 1).max(1)
    for chunk, direction in ((1, "forward"), (3, "backward")):
        out = sweep.infer(s.images, s.K, s.E, depths, direction=direction, chunk=chunk)
        assert_same_winner(out["index"], index, vol, 1e-9, f"zncc {direction}/{chunk}")
        assert torch.allclose(out["prob"], prob, atol=1e-10)
        same = out["index"] == index
        assert_close(out["depth"][same], subplane_depth(vol, depths)[same], 1e-9, f"zncc {direction}/{chunk} depth")


def test_zncc_sweep_on_generated_scene(tmp_path):
    root = tmp_path / "scene"
    # a DTU-like ring with occlusions, shading and per-view photometric variation; few GT samples (fast)
    synthetic.generate_scene(root, seed=0, num_views=5, size=(160, 128), kind="ring", num_depth=NUM_DEPTH,
                             gt_samples=20_000, gt_points=5_000, supersample=1)
    scene = Scene.from_folder(root)
    ref_id = scene.ids[0]
    ref = scene.load_view(ref_id)
    views = [ref] + [scene.load_view(i) for i in scene.source_ids(ref_id, 4)]
    images = torch.stack([torch.from_numpy(v.image).permute(2, 0, 1).double() for v in views])[None]
    K = torch.stack([torch.from_numpy(v.K) for v in views])[None]
    E = torch.stack([torch.from_numpy(v.E) for v in views])[None]
    gt = torch.from_numpy(ref.depth).double()[None]
    depths = depth_hypotheses(ref.depth_min, ref.depth_max, NUM_DEPTH, inverse=False)
    out = ZNCCSweep(scale=0.5).infer(images, K, E, depths)
    frac, n = _fraction_within(out, gt, ref.depth_min, ref.depth_max, NUM_DEPTH, inverse=False)
    assert n > 1000  # of 80x64 working pixels; the rest is background or object borders
    assert frac > 0.6, frac  # measured 0.78
