"""Sub-plane depth (``--subplane K``, the default of ``rmvsnet depth``): the softmax-weighted mean plane index
over the winner ± K planes, kept while streaming in O(K·h·w), against a brute-force computation on the full
volume in float64; the index-to-depth map in the planes' own spacing against closed forms and finite
differences; the CLI's default is the engine's; a negative K is a clear error."""

from __future__ import annotations

import pytest
import torch
from _compare import assert_same_winner
from _rigs import one_thread, random_model, ring_rig, window_mean_index  # noqa: F401 - one_thread is autouse

from rmvsnet.errors import InputError
from rmvsnet.geometry import depth_at_index, depth_hypotheses
from rmvsnet.inference import estimate_memory_bytes, infer
from rmvsnet.models.streaming import DEFAULT_SUBPLANE, StreamingWinnerTakeAll


def feed(acc: StreamingWinnerTakeAll, logits: torch.Tensor, order: torch.Tensor, chunk: int) -> None:
    for s in range(0, order.shape[0], chunk):
        idx = order[s : s + chunk]
        acc.update(logits[:, idx], idx)


@pytest.mark.parametrize("k", [1, 3])
@pytest.mark.parametrize("descending", [False, True])
@pytest.mark.parametrize("chunk", [1, 2, 5, 40])
def test_window_equals_the_full_volume(k, descending, chunk):
    """Any chunking, either sweep direction: the streamed mean index equals the full volume's to 1e-12."""
    g = torch.Generator().manual_seed(10 * k + chunk)
    logits = 3 * torch.randn(2, 23, 5, 6, generator=g, dtype=torch.float64)
    order = torch.arange(23).flip(0) if descending else torch.arange(23)
    acc = StreamingWinnerTakeAll(k)
    feed(acc, logits, order, chunk)
    _, index, _ = acc.result()
    assert bool((index == logits.argmax(1)).all())
    want = window_mean_index(logits, k)
    err = float((acc.mean_index() - want).abs().max())
    print(f"k={k} descending={descending} chunk={chunk}: largest difference {err:.2e}")
    assert err <= 1e-12
    # it moved off the planes (the test is not vacuous) and stayed within k planes of the winner
    off = acc.mean_index() - index
    assert float(off.abs().max()) > 0.05 and float(off.abs().max()) <= k


def test_window_at_the_ends_and_zero_window():
    """A winner at plane 0 or D − 1 averages only the planes that exist; K = 0 is the winner's index."""
    # (1, 4, 2, 1): pixel 0 scores 5, 4, 0, 0 over the planes; pixel 1 scores 0, 0, 4, 5
    logits = torch.tensor([[5.0, 4.0, 0.0, 0.0], [0.0, 0.0, 4.0, 5.0]], dtype=torch.float64).T[None, :, :, None]
    acc = StreamingWinnerTakeAll(2)
    feed(acc, logits, torch.arange(4), 3)
    e = torch.exp(torch.tensor(-1.0, dtype=torch.float64))
    e5 = torch.exp(torch.tensor(-5.0, dtype=torch.float64))
    want = torch.stack([(e + 2 * e5) / (1 + e + e5), 3 - (e + 2 * e5) / (1 + e + e5)])
    assert torch.allclose(acc.mean_index()[0, :, 0], want, rtol=0, atol=1e-12)
    zero = StreamingWinnerTakeAll()
    feed(zero, logits, torch.arange(4), 3)
    assert zero.mean_index()[0, :, 0].tolist() == [0.0, 3.0]


def test_out_of_order_feed_leaves_out_only_unseen_neighbours():
    """Planes fed out of monotone order: the winner is still exact, and the mean index uses a subset of the
    window that contains the winner (a documented limit; the engine always sweeps monotonically)."""
    g = torch.Generator().manual_seed(3)
    logits = torch.randn(1, 12, 4, 4, generator=g, dtype=torch.float64)
    order = torch.tensor([6, 7, 8, 0, 1, 2, 9, 10, 11, 3, 4, 5])
    acc = StreamingWinnerTakeAll(2)
    feed(acc, logits, order, 3)
    _, index, _ = acc.result()
    assert bool((index == logits.argmax(1)).all())
    off = acc.mean_index() - index
    assert float(off.abs().max()) <= 2


def test_depth_at_index_in_the_planes_spacing():
    """Inverse planes: linear in 1/d between planes; uniform planes: linear in d; integers give the planes;
    finite differences match the gradient in the index."""
    inv = depth_hypotheses(0.5, 6.0, 7)
    uni = depth_hypotheses(0.5, 6.0, 7, inverse=False)
    f = torch.tensor([[[0.0, 2.25, 5.5, 6.0]]], dtype=torch.float64)
    for planes, inverse in ((inv, True), (uni, False)):
        got = depth_at_index(planes, f)[0, 0]
        lo, t = f.floor().long().clamp(max=5)[0, 0], (f - f.floor().clamp(max=5))[0, 0]
        a, b = planes[0, lo], planes[0, lo + 1]
        want = 1 / ((1 - t) / a + t / b) if inverse else (1 - t) * a + t * b
        assert torch.allclose(got, want, rtol=1e-12, atol=0), (inverse, got, want)
    ints = torch.arange(7, dtype=torch.float64).reshape(1, 1, 7)
    assert torch.allclose(depth_at_index(inv, ints)[0, 0], inv[0], rtol=1e-14, atol=0)
    x = torch.tensor([[[1.3, 4.7]]], dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda i: depth_at_index(inv, i), (x,))


def test_engine_subplane_equals_the_full_volume():
    """The engine's ``both`` sweep in tiles, float64: the depth at the mean index over the winner ± K of the
    two full volumes' mean, to 1e-9 of the range, where the winners agree (all pixels here)."""
    from rmvsnet.inference import exact_overlap

    model = random_model(4)
    images, K, E = ring_rig(3, 96, 64, seed=5)
    depths = depth_hypotheses(0.8, 3.0, 9)
    with torch.no_grad():
        logits = model(images, K, E, depths, ("forward", "backward")).double().mean(0)
    want = depth_at_index(depths, window_mean_index(logits, DEFAULT_SUBPLANE))
    got = infer(model, images, K, E, depths, backend="torch", direction="both", chunk=2, tile=32,
                overlap=exact_overlap(model, 9))
    # two code paths (tiled streaming vs the full volume): the same winner, or a near-tie rounding swapped
    assert_same_winner(got["index"], logits.argmax(1), logits, 1e-9, "engine vs full volume")
    same = got["index"] == logits.argmax(1)
    assert float(same.double().mean()) >= 0.995
    err = float((got["depth"] - want)[same].abs().max())
    print(f"engine sub-plane depth vs the full volume: largest difference {err:.2e}")
    assert err <= 1e-9 * (3.0 - 0.8)
    plane = infer(model, images, K, E, depths, backend="torch", direction="both", chunk=2, subplane=0)
    assert torch.allclose(plane["depth"], depths[0][plane["index"]], rtol=1e-15, atol=0)
    assert float((plane["depth"] - got["depth"]).abs().max()) > 1e-3  # the default moved the depths


def test_zncc_and_full_volume_models_take_the_window():
    """The ZNCC sweep's own streaming infer and a full-volume model (cnn3d) give the same sub-plane rule."""
    from rmvsnet.models import build_model

    images, K, E = ring_rig(3, 64, 48, seed=2)
    depths = depth_hypotheses(0.8, 3.0, 8)
    zn = build_model("zncc").double()
    with torch.no_grad():
        logits = zn(images, K, E, depths)[0].double()
        got = zn.infer(images, K, E, depths)
    want = depth_at_index(depths, window_mean_index(logits, DEFAULT_SUBPLANE))
    assert float((got["depth"] - want).abs().max()) <= 1e-9
    torch.manual_seed(0)
    cnn = build_model("cnn3d").double().eval()
    with torch.no_grad():
        logits = cnn(images, K, E, depths)[0].double()
        got = cnn.infer(images, K, E, depths, subplane=2)
    want = depth_at_index(depths, window_mean_index(logits, 2))
    assert float((got["depth"] - want).abs().max()) <= 1e-9


def test_negative_subplane_is_a_clear_error():
    model = random_model(1)
    images, K, E = ring_rig(2, 32, 32, seed=1)
    with pytest.raises(InputError, match="subplane must be >= 0"):
        infer(model, images, K, E, depth_hypotheses(0.8, 3.0, 4), subplane=-1)
    with pytest.raises(ValueError, match="window must be >= 0"):
        StreamingWinnerTakeAll(-2)


def test_cli_default_and_memory():
    from rmvsnet.cli import build_parser
    from rmvsnet.inference import EngineOptions
    from rmvsnet.pipeline.depth import DepthOptions

    parser, _ = build_parser()
    for cmd in (["depth", "scene", "-o", "out"], ["reconstruct", "scene", "-o", "out"], ["demo"]):
        assert parser.parse_args(cmd).subplane == DEFAULT_SUBPLANE, cmd
    assert EngineOptions().subplane == DepthOptions().subplane == DEFAULT_SUBPLANE
    # the window is counted: 3K + 2 floats per pixel of the swept crop (before the margin)
    a, b = (estimate_memory_bytes(512, 640, 5, 192, subplane=k) for k in (0, 3))
    assert b > a
    assert b - a < 0.2 * a  # small beside the sweep's own working set


def test_cli_negative_subplane_exits_2(tmp_path, capsys):
    from rmvsnet.cli import main
    from rmvsnet.data.synthetic import generate_scene

    generate_scene(tmp_path / "s", seed=3, num_views=3, size=(64, 48), num_depth=8)
    capsys.readouterr()
    rc = main(["depth", str(tmp_path / "s"), "-o", str(tmp_path / "o"), "--subplane", "-1", "--no-refine",
               "--backend", "torch"])
    err = capsys.readouterr().err
    assert rc == 2, err
    assert "subplane" in err and len(err.strip().splitlines()) == 1
    depths = tmp_path / "o" / "depths"
    assert not depths.exists() or not any(depths.iterdir())
