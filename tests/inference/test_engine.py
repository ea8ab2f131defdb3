"""The depth engine against independent references: the training pass's full volume (every plane's logits,
then argmax/softmax in float64) for the torch backend, the torch backend for the native one, tiled against
untiled; every model kind goes through it (streaming RMVSNet variants swept, an untileable model untiled on
torch, cnn3d/zncc through their own infer). Each comparison prints its largest difference."""

from __future__ import annotations

import pytest
import torch
from _engine_agree import assert_near_ties, assert_winners_agree
from _rigs import full_volume_winner, one_thread, random_model, ring_rig  # noqa: F401 - one_thread is autouse

from rmvsnet import native
from rmvsnet.errors import InputError
from rmvsnet.geometry import depth_hypotheses
from rmvsnet.inference import DEFAULT_DIRECTION, exact_overlap, infer
from rmvsnet.models import build_model

needs_native = pytest.mark.skipif(not native.available(), reason=f"native kernels: {native.disabled_reason()}")


@pytest.mark.parametrize("direction", ["forward", "backward", "both"])
@pytest.mark.parametrize("regularizer", ["gru", "spatial", "wta"])
def test_torch_backend_equals_full_volume_softmax(regularizer, direction):
    """float64: the streaming winner and its exact probability equal argmax/softmax of the whole volume
    to 1e-10, untiled and in tiles with the exact overlap."""
    model = random_model(1, regularizer=regularizer)
    images, K, E = ring_rig(3, 96, 64, seed=2)
    depths = depth_hypotheses(0.8, 3.0, 7)
    want = full_volume_winner(model, images, K, E, depths, direction)
    whole = infer(model, images, K, E, depths, backend="torch", direction=direction, chunk=3)
    assert_winners_agree(whole, want, prob_atol=1e-10, min_same=1.0, label=f"{regularizer} {direction} untiled")
    tiled = infer(model, images, K, E, depths, backend="torch", direction=direction, chunk=3, tile=32,
                  overlap=exact_overlap(model, 7))
    assert_winners_agree(tiled, want, prob_atol=1e-10, min_same=1.0, label=f"{regularizer} {direction} tiled")


@needs_native
@pytest.mark.parametrize("regularizer", ["gru", "spatial", "wta"])
def test_native_backend_equals_torch_backend(regularizer):
    """float64 to 1e-10 (against the full volume as well); float32: wherever either backend's winner is not
    float64's, it is a near-tie (its float64 logit within twice float32's own logit error of the best: the
    float32 training pass against float64), and where the two backends agree their probabilities agree to
    1e-4."""
    model = random_model(3, regularizer=regularizer)
    images, K, E = ring_rig(4, 128, 96, seed=4)
    depths = depth_hypotheses(0.8, 3.0, 10)
    want = full_volume_winner(model, images, K, E, depths, DEFAULT_DIRECTION)
    t = {}
    got = infer(model, images, K, E, depths, backend="native", timings=t, tile=64)
    assert t["native"] == 1.0 and t["tiles"] == 4
    ref = infer(model, images, K, E, depths, backend="torch", tile=64)
    assert_winners_agree(got, ref, prob_atol=1e-10, label=f"{regularizer} float64 native vs torch")
    exact = infer(model, images, K, E, depths, backend="native")
    assert_winners_agree(exact, want, prob_atol=1e-10, label=f"{regularizer} float64 native vs full volume")
    model32 = model.float()
    i32, K32, E32, d32 = images.float(), K.float(), E.float(), depths.float()
    got32 = infer(model32, i32, K32, E32, d32, backend="native")
    ref32 = infer(model32, i32, K32, E32, d32, backend="torch")
    # float32's own rounding level of the logits: the training pass in float32 vs float64
    err32 = float((full_volume_winner(model32, i32, K32, E32, d32, DEFAULT_DIRECTION)["logits"]
                   - want["logits"]).abs().max())
    tie = 2 * err32
    assert_near_ties(got32["index"], want["logits"], tie, f"{regularizer} float32 native")
    assert_near_ties(ref32["index"], want["logits"], tie, f"{regularizer} float32 torch")
    same = got32["index"] == ref32["index"]
    dprob = (got32["prob"] - ref32["prob"])[same].abs().max().item()
    print(f"{regularizer} float32 native vs torch: same plane at {same.double().mean():.4f}, |Δprob| {dprob:.1e}")
    assert dprob <= 1e-4


def test_untileable_model_runs_untiled_on_torch():
    """``tileable = False``: auto picks torch, the result is the model's own streaming infer; a tile or the
    native backend is refused with a one-line InputError."""
    model = random_model(5)
    model.tileable = False
    images, K, E = ring_rig(3, 64, 48, seed=6)
    depths = depth_hypotheses(0.8, 3.0, 6)
    t = {}
    got = infer(model, images, K, E, depths, timings=t)
    assert t["native"] == 0.0 and t["tiles"] == 1
    assert_winners_agree(got, full_volume_winner(model, images, K, E, depths, DEFAULT_DIRECTION), prob_atol=1e-10,
                         min_same=1.0, label="untileable vs full volume")
    with pytest.raises(InputError, match="cannot be tiled"):
        infer(model, images, K, E, depths, tile=16)
    with pytest.raises(InputError, match="--backend native"):
        infer(model, images, K, E, depths, backend="native")


def test_authors_model_goes_through_the_engine():
    """The authors' release architecture (GroupNorm over whole planes) through the engine (never tiled, never
    native: its wrapper runs its own streaming infer), equal to the softmax of its own full volume."""
    authors = pytest.importorskip("rmvsnet.models.authors")
    torch.manual_seed(0)
    model = authors.AuthorsRMVSNet().double().eval()
    images, K, E = ring_rig(3, 64, 48, seed=7)
    depths = depth_hypotheses(0.8, 3.0, 5)
    t = {}
    got = infer(model, images, K, E, depths, timings=t)
    assert t["native"] == 0.0
    assert_winners_agree(got, full_volume_winner(model, images, K, E, depths, DEFAULT_DIRECTION), prob_atol=1e-10,
                         min_same=1.0, label="authors vs full volume")


@pytest.mark.parametrize("name", ["cnn3d", "zncc"])
def test_models_that_cannot_stream_run_their_own_infer(name):
    torch.manual_seed(0)
    model = build_model(name).eval()
    images, K, E = (x.float() for x in ring_rig(3, 64, 48, seed=8))
    depths = depth_hypotheses(0.8, 3.0, 8).float()
    got = infer(model, images, K, E, depths)
    want = model.infer(images, K, E, depths, chunk=4)
    assert_winners_agree(got, want, prob_atol=1e-6, min_same=1.0, label=name)
    with pytest.raises(InputError, match="streaming regularizer"):
        infer(model, images, K, E, depths, tile=32)


def test_eval_mode_and_bad_options():
    model = random_model(0)
    images, K, E = ring_rig(2, 64, 48)
    depths = depth_hypotheses(0.8, 3.0, 4)
    with pytest.raises(InputError, match="eval"):
        infer(model.train(), images, K, E, depths)
    model.eval()
    with pytest.raises(InputError, match="--backend must be one of"):
        infer(model, images, K, E, depths, backend="gpu")
    with pytest.raises(TypeError):
        infer(model, images, K, E, depths, tiles=3)  # not an option: a typo fails loudly


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_cuda_torch_backend_matches_cpu():
    model = random_model(2, dtype=torch.float32)
    images, K, E = (x.float() for x in ring_rig(3, 128, 96, seed=9))
    depths = depth_hypotheses(0.8, 3.0, 12).float()
    cpu = infer(model, images, K, E, depths, backend="torch")
    t = {}
    gpu = infer(model.cuda(), images.cuda(), K.cuda(), E.cuda(), depths.cuda(), timings=t, tile=64)  # auto: torch
    assert t["native"] == 0.0
    assert_winners_agree({k: v.cpu() for k, v in gpu.items()}, cpu, prob_atol=1e-4, label="cuda vs cpu")
