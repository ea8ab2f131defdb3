"""Temperature scaling baked into the weights (rmvsnet.weights.scale_scores): the scores of every plane are
scaled exactly, the winners stay, and the engine's probability is the softmax of the scaled scores,
computed here independently from the original model's full volume (float64)."""

from __future__ import annotations

import pytest
import torch
from _rigs import full_volume_winner, one_thread, random_model, ring_rig  # noqa: F401 - one_thread is autouse

from rmvsnet import native
from rmvsnet.errors import InputError
from rmvsnet.geometry import depth_hypotheses
from rmvsnet.inference import DEFAULT_DIRECTION, infer
from rmvsnet.models import build_model
from rmvsnet.weights import scale_scores

FACTOR = 1 / 0.7  # temperature 0.7
needs_native = pytest.mark.skipif(not native.available(), reason=f"native kernels: {native.disabled_reason()}")


def _model(name: str) -> torch.nn.Module:
    if name == "authors":
        from rmvsnet.models.authors import AuthorsRMVSNet

        torch.manual_seed(0)
        return AuthorsRMVSNet().double().eval()
    if name == "cnn3d":
        torch.manual_seed(0)
        return build_model("cnn3d").double().eval()
    return random_model(1, regularizer=name)


def _logits(model, images, K, E, depths) -> torch.Tensor:
    with torch.no_grad():
        return model(images, K, E, depths, ("forward",))[0]  # (B, D, h, w)


@pytest.mark.parametrize("name", ["gru", "spatial", "wta", "cnn3d", "authors"])
def test_scores_scale_exactly_and_the_input_model_is_kept(name):
    model = _model(name)
    before = {k: v.clone() for k, v in model.state_dict().items()}
    images, K, E = ring_rig(3, 64, 48, seed=3)
    depths = depth_hypotheses(0.8, 3.0, 8)
    want = FACTOR * _logits(model, images, K, E, depths)
    got = _logits(scale_scores(model, FACTOR), images, K, E, depths)
    err = float((got - want).abs().max() / want.abs().max())
    print(f"{name}: largest relative difference of the scaled scores {err:.1e}")
    assert err < 1e-12
    assert all(torch.equal(v, before[k]) for k, v in model.state_dict().items())


@pytest.mark.parametrize("backend", ["torch", pytest.param("native", marks=needs_native)])
@pytest.mark.parametrize("regularizer", ["gru", "spatial", "wta"])
def test_engine_winners_kept_and_probability_is_softmax_of_scaled_scores(regularizer, backend):
    """Through the engine (in tiles): the same plane at every pixel as the unscaled weights, and the winner's
    probability equal to softmax(k * scores) of the unscaled full volume. A random model's scores are nearly
    flat (winners at about 1 / D): they are brought to unit spread over the planes first."""
    k = FACTOR
    model = random_model(2, regularizer=regularizer)
    images, K, E = ring_rig(3, 96, 64, seed=4)
    depths = depth_hypotheses(0.8, 3.0, 10)
    model = scale_scores(model, 1 / float(_logits(model, images, K, E, depths).std(1).mean()))
    logits = full_volume_winner(model, images, K, E, depths, DEFAULT_DIRECTION)["logits"]
    want_prob = torch.softmax(k * logits, 1).max(1).values
    t: dict = {}
    # the winning plane's depth (subplane=0): scaling the scores moves a sub-plane depth by design
    base = infer(model, images, K, E, depths, backend=backend, subplane=0)
    got = infer(scale_scores(model, k), images, K, E, depths, backend=backend, tile=64, timings=t, subplane=0)
    assert t["native"] == (1.0 if backend == "native" else 0.0)
    # the same winner wherever the full volume's best two planes are not a near-tie (the scaled and tiled run
    # rounds differently, so an exact tie may resolve either way on another CPU)
    top2 = logits.topk(2, dim=1).values
    clear = (top2[:, 0] - top2[:, 1]) > 1e-9 * logits.abs().amax()
    assert clear.float().mean() > 0.99
    assert bool((got["index"] == base["index"])[clear].all())
    torch.testing.assert_close(got["depth"][clear], base["depth"][clear], rtol=1e-12, atol=0)
    err = float((got["prob"] - want_prob).abs().max())
    rise = float((got["prob"] - base["prob"]).mean())
    print(f"{regularizer} {backend}: |prob - softmax({k:g} scores)| <= {err:.1e}; mean rise of the winner's "
          f"probability {rise:.3f}")
    assert err < 1e-10
    # a temperature below 1 sharpens: no winner's probability falls, and on average they rise visibly
    assert bool((got["prob"] >= base["prob"] - 1e-12).all()) and rise > 0.02


def test_bad_factor_and_models_without_scores():
    model = build_model("wta")
    for bad in (0.0, -1.0, float("nan"), float("inf")):
        with pytest.raises(InputError, match="positive finite"):
            scale_scores(model, bad)
    with pytest.raises(InputError, match="no learned scores"):
        scale_scores(build_model("zncc"), 2.0)
