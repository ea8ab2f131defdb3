"""Streaming inference (O(h·w) state) must equal the full-volume path of the same weights."""

from __future__ import annotations

import pytest
import torch
from _compare import assert_same_winner
from _engine_agree import assert_close
from _rigs import randomize_batchnorm, subplane_depth

from rmvsnet.geometry import depth_hypotheses
from rmvsnet.models import RMVSNet

NUM_DEPTH = 12
LOGIT_SPREAD = 2.0  # target std of the random logits over depth


@pytest.fixture(scope="module", params=["gru", "spatial", "wta"])
def model_and_inputs(request, plane_scene):
    torch.manual_seed(1)
    model = RMVSNet(regularizer=request.param)
    randomize_batchnorm(model)
    model = model.double().eval()
    s = plane_scene
    images, K, E = s.images[:, :3], s.K[:, :3], s.E[:, :3]
    depths = depth_hypotheses(s.depth_min, s.depth_max, NUM_DEPTH)
    with torch.no_grad():
        # sharpen the random scores (the last conv is linear) so the softmax is far from uniform
        spread = model(images, K, E, depths)[0].std(dim=1).mean()
        last_conv = [m for m in model.regularizer.modules() if isinstance(m, torch.nn.Conv2d)][-1]
        last_conv.weight.mul_(LOGIT_SPREAD / spread)
        logits = model(images, K, E, depths, ("forward", "backward"))
    return model, (images, K, E, depths), logits


@pytest.mark.parametrize("direction", ["forward", "backward"])
@pytest.mark.parametrize("chunk", [1, 3])
def test_streaming_matches_full_volume(model_and_inputs, direction, chunk):
    model, (images, K, E, depths), logits = model_and_inputs
    full = logits[0 if direction == "forward" else 1]  # (B, D, h, w), ascending depth
    prob_full, index_full = torch.softmax(full, dim=1).max(dim=1)
    out = model.infer(images, K, E, depths, direction=direction, chunk=chunk)
    assert out["index"].dtype == torch.int64
    assert_same_winner(out["index"], index_full, full, 1e-9, f"{direction}/{chunk}")
    assert torch.allclose(out["prob"], prob_full, atol=1e-5, rtol=0)
    # the depth at the mean plane index over the winner ± DEFAULT_SUBPLANE planes, as over the full volume
    same = out["index"] == index_full  # where the winners agree (not at a near-tie), the same window
    assert_close(out["depth"][same], subplane_depth(full, depths)[same], 1e-9, f"{direction}/{chunk} depth")
    # probabilities actually vary (the comparison is not between constants)
    assert float(prob_full.max() - prob_full.min()) > 1e-3


@pytest.mark.parametrize("chunk", [1, 5])
def test_both_directions_streamed_equal_the_mean_of_the_two_full_volumes(model_and_inputs, chunk):
    """``direction="both"``: each plane scored by the mean of its forward and backward logits, streamed (the
    forward scores kept, then the backward sweep) equal to argmax/softmax of the two full volumes' mean;
    a non-recurrent regularizer gives its one sweep's result."""
    model, (images, K, E, depths), logits = model_and_inputs
    full = logits.mean(0)  # (B, D, h, w)
    prob_full, index_full = torch.softmax(full, dim=1).max(dim=1)
    out = model.infer(images, K, E, depths, direction="both", chunk=chunk)
    assert_same_winner(out["index"], index_full, full, 1e-9, f"both/{chunk}")
    assert torch.allclose(out["prob"], prob_full, atol=1e-9, rtol=0)
    ref = model.infer(images, K, E, depths, direction="both", streaming=False)
    assert torch.allclose(out["prob"], ref["prob"], atol=1e-9, rtol=0)
    same = (out["index"] == index_full) & (ref["index"] == index_full)
    assert_close(out["depth"][same], subplane_depth(full, depths)[same], 1e-9, f"both/{chunk} depth")
    assert_close(ref["depth"][same], subplane_depth(full, depths)[same], 1e-9, f"both/{chunk} depth, full volumes")
    if model.regularizer.recurrent:  # the mean is not either sweep alone (the test is not vacuous)
        fwd = model.infer(images, K, E, depths, direction="forward")
        assert float((out["prob"] - fwd["prob"]).abs().max()) > 1e-3
    else:
        fwd = model.infer(images, K, E, depths, direction="forward", chunk=chunk)
        assert torch.allclose(out["prob"], fwd["prob"], atol=1e-12, rtol=0)


def test_directions_stacked_equal_separate_runs(model_and_inputs):
    model, (images, K, E, depths), logits = model_and_inputs
    with torch.no_grad():
        fwd = model(images, K, E, depths, ("forward",))[0]
        bwd = model(images, K, E, depths, ("backward",))[0]
        # an independent backward sweep: the regularizer on the depth-flipped volume, flipped back
        feats = model.features(images)
        vol = model.cost_volume(feats, model.feature_intrinsics(K), E, depths)
        bwd_manual = model.regularizer(vol.flip(2)).flip(1)
    assert torch.allclose(logits[0], fwd, atol=1e-12)
    assert torch.allclose(logits[1], bwd, atol=1e-12)
    assert torch.allclose(bwd, bwd_manual, atol=1e-12)
    if model.regularizer.recurrent:  # the GRU sees the planes in a different order
        assert not torch.allclose(fwd, bwd, atol=1e-6)
    else:
        assert torch.allclose(fwd, bwd, atol=1e-12)


def test_full_volume_infer_equals_streaming(model_and_inputs):
    model, (images, K, E, depths), _ = model_and_inputs
    a = model.infer(images, K, E, depths, streaming=True, chunk=4)
    b = model.infer(images, K, E, depths, streaming=False)
    with torch.no_grad():
        scores = model(images, K, E, depths)[0]
    assert_same_winner(a["index"], b["index"], scores, 1e-9, "streaming vs volume")
    assert torch.allclose(a["prob"], b["prob"], atol=1e-10)
    same = a["index"] == b["index"]
    assert_close(a["depth"][same], b["depth"][same], 1e-9, "streaming vs volume depth")


def test_cnn3d_full_volume_infer(plane_scene):
    torch.manual_seed(0)
    model = RMVSNet(regularizer="cnn3d", cnn3d_base_channels=4).double().eval()
    s = plane_scene
    images, K, E = s.images[:, :2], s.K[:, :2], s.E[:, :2]
    depths = depth_hypotheses(s.depth_min, s.depth_max, 11)  # not a multiple of 8: padded inside
    with torch.no_grad():
        logits = model(images, K, E, depths)[0]
    assert logits.shape == (1, 11, 16, 20)
    out = model.infer(images, K, E, depths)
    prob, index = torch.softmax(logits, 1).max(1)
    assert_same_winner(out["index"], index, logits, 1e-9, "cnn3d")
    assert torch.allclose(out["prob"], prob, atol=1e-10)
    same = out["index"] == index
    assert_close(out["depth"][same], subplane_depth(logits, depths)[same], 1e-9, "cnn3d depth")


def test_float32_model_accepts_float64_cameras(plane_scene):
    model = RMVSNet().eval()
    s = plane_scene
    out = model.infer(s.images[:, :2].float(), s.K[:, :2], s.E[:, :2], depth_hypotheses(s.depth_min, s.depth_max, 4))
    assert out["depth"].dtype == torch.float32 and out["prob"].dtype == torch.float32
    assert bool(((out["prob"] > 0) & (out["prob"] <= 1)).all())
