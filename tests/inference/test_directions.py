"""The engine's ``"both"`` sweep (the default of ``rmvsnet depth``): each plane scored by the mean of the
forward and backward sweeps' scores, against the two full volumes in float64; the first P planes with
``max_planes``; the memory model counts the kept scores (the one term that grows with D); the CLI's default
is the engine's."""

from __future__ import annotations

import pytest
import torch
from _engine_agree import assert_winners_agree
from _rigs import one_thread, random_model, ring_rig, subplane_depth  # noqa: F401 - one_thread is autouse

from rmvsnet.errors import InputError
from rmvsnet.geometry import depth_hypotheses
from rmvsnet.inference import DEFAULT_DIRECTION, estimate_memory_bytes, estimate_model_memory_bytes, infer


def _mean_volume_winner(model, images, K, E, depths, planes=None) -> dict:
    """Argmax/softmax (float64) of the mean of the two full volumes, over the planes ``planes`` (default all)."""
    with torch.no_grad():
        logits = model(images, K, E, depths, ("forward", "backward")).double().mean(0)  # (B, D, h, w)
    if planes is not None:
        logits = logits[:, planes]
    prob, index = torch.softmax(logits, 1).max(1)
    if planes is not None:
        index = planes[index]
    planes_depths = depths if planes is None else depths[:, planes]
    return {"index": index, "prob": prob, "depth": subplane_depth(logits, planes_depths), "logits": logits}


def test_default_is_both():
    from rmvsnet.cli import build_parser
    from rmvsnet.inference import EngineOptions
    from rmvsnet.pipeline.depth import DepthOptions

    assert DEFAULT_DIRECTION == "both" == EngineOptions().direction == DepthOptions().direction
    parser, _ = build_parser()
    for cmd in (["depth", "scene", "-o", "out"], ["reconstruct", "scene", "-o", "out"], ["demo"]):
        assert parser.parse_args(cmd).direction == DEFAULT_DIRECTION, cmd


@pytest.mark.parametrize("tile", [None, 32])
def test_both_in_tiles_equals_the_mean_volume(tile):
    """float64, tiled with the exact overlap and untiled: the winner of the mean of the two volumes and its
    softmax probability to 1e-10; and it differs from the forward sweep alone (the test is not vacuous)."""
    from rmvsnet.inference import exact_overlap
    from rmvsnet.weights import scale_scores

    model = random_model(4)
    images, K, E = ring_rig(3, 96, 64, seed=5)
    depths = depth_hypotheses(0.8, 3.0, 9)
    spread = float(_mean_volume_winner(model, images, K, E, depths)["logits"].std(1).mean())
    model = scale_scores(model, 1 / spread)  # an untrained net's mean scores are nearly flat: unit spread
    want = _mean_volume_winner(model, images, K, E, depths)
    kw = {} if tile is None else {"tile": tile, "overlap": exact_overlap(model, 9)}
    got = infer(model, images, K, E, depths, backend="torch", direction="both", chunk=2, **kw)
    assert_winners_agree(got, want, prob_atol=1e-10, min_same=1.0, label=f"both tile={tile}")
    fwd = infer(model, images, K, E, depths, backend="torch", direction="forward", chunk=2, **kw)
    assert float((fwd["index"] != got["index"]).double().mean()) > 0.05


def test_both_with_max_planes_sweeps_the_first_planes_both_ways():
    model = random_model(6)
    images, K, E = ring_rig(3, 64, 48, seed=7)
    depths = depth_hypotheses(0.8, 3.0, 8)
    got = infer(model, images, K, E, depths, backend="torch", direction="both", max_planes=5)
    assert int(got["index"].max()) < 5
    # the first 5 planes swept alone (a recurrent sweep over fewer planes is the same sweep cut short)
    want = _mean_volume_winner(model, images, K, E, depths[:, :5])
    assert_winners_agree(got, want, prob_atol=1e-10, min_same=1.0, label="both, first 5 planes")


def test_unknown_direction_is_a_clear_error():
    model = random_model(1)
    images, K, E = ring_rig(2, 32, 32, seed=1)
    with pytest.raises(InputError, match="direction must be one of"):
        infer(model, images, K, E, depth_hypotheses(0.8, 3.0, 4), direction="sideways")


def test_memory_model_counts_the_kept_scores():
    """``both``: D floats more per pixel of the swept crop (before the margin); one sweep: nothing grows with D
    but the D homographies."""
    from rmvsnet.models import build_model

    H, W, N = 512, 640, 5
    one = [estimate_memory_bytes(H, W, N, D) for D in (128, 256)]
    two = [estimate_memory_bytes(H, W, N, D, both=True) for D in (128, 256)]
    assert one[1] - one[0] == pytest.approx(1.1 * 128 * 9 * 8, abs=1)  # the homographies, times the margin
    kept = (two[1] - two[0]) - (one[1] - one[0])  # 128 more planes of (H/4)(W/4) floats, times the margin
    assert kept == pytest.approx(1.1 * 128 * (H // 4) * (W // 4) * 4, rel=1e-6)
    gru, spatial = build_model("gru"), build_model("spatial")
    assert estimate_model_memory_bytes(gru, H, W, N, 192, direction="both") > \
        estimate_model_memory_bytes(gru, H, W, N, 192, direction="forward")
    assert estimate_model_memory_bytes(spatial, H, W, N, 192, direction="both") == \
        estimate_model_memory_bytes(spatial, H, W, N, 192, direction="forward")  # one sweep: nothing kept
