"""The sliding-window 3D U-Net (``cnn3d-window``): the whole-volume U-Net when D <= window, each plane's score from
the window it is most central in (recomputed independently), the streaming path equal to the all-at-once one,
and a buffer that does not grow with D."""

from __future__ import annotations

import pytest
import torch
from _compare import assert_same_winner
from _rigs import randomize_batchnorm

from rmvsnet.models import CostVolumeUNet3D, RMVSNet, SlidingWindowUNet3D
from rmvsnet.models.streaming import StreamingWinnerTakeAll

C, H, W = 4, 5, 6  # small cost channels and plane size
ATOL = 1e-10  # float64: one code path's rounding against another's


def _nets(window: int, stride: int) -> tuple[SlidingWindowUNet3D, CostVolumeUNet3D]:
    """A windowed U-Net and a whole-volume one with the same (random) weights, float64, eval mode."""
    torch.manual_seed(0)
    windowed = SlidingWindowUNet3D(C, base_channels=2, window=window, stride=stride)
    randomize_batchnorm(windowed)
    whole = CostVolumeUNet3D(C, base_channels=2)
    whole.load_state_dict(windowed.state_dict())
    return windowed.double().eval(), whole.double().eval()


def _volume(D: int, seed: int = 1) -> torch.Tensor:
    return torch.rand(1, C, D, H, W, generator=torch.Generator().manual_seed(seed), dtype=torch.float64)


def _claimed_window(p: int, D: int, window: int, stride: int) -> int:
    """Brute force, independent of the module: the start of the window (regular starts 0, stride, ... that fit,
    plus one ending at the last plane) whose centre is nearest to plane p, ties to the earlier window."""
    starts = [s for s in range(0, D) if s % stride == 0 and s + window <= D]
    if D - window not in starts:
        starts.append(D - window)
    return min(starts, key=lambda s: (abs(p - (s + (window - 1) / 2)), s))


@pytest.mark.parametrize("D", [5, 16, 13])
def test_short_sweep_is_the_whole_volume_unet(D):
    windowed, whole = _nets(window=16, stride=8)
    vol = _volume(D)
    with torch.no_grad():
        got, want = windowed(vol), whole(vol)
    assert got.shape == (1, D, H, W)
    assert torch.allclose(got, want, atol=ATOL, rtol=0)


@pytest.mark.parametrize(("D", "window", "stride"), [(40, 16, 8), (37, 16, 8), (41, 16, 4), (30, 8, 8), (23, 16, 16)])
def test_each_plane_from_its_most_central_window(D, window, stride):
    windowed, whole = _nets(window, stride)
    vol = _volume(D)
    with torch.no_grad():
        got = windowed(vol)
        assert got.shape == (1, D, H, W)  # every plane scored exactly once (no more, no fewer)
        starts = set()
        for p in range(D):
            s = _claimed_window(p, D, window, stride)
            starts.add(s)
            want = whole(vol[:, :, s : s + window])[:, p - s]  # the whole-volume U-Net on that window alone
            assert torch.allclose(got[:, p], want, atol=ATOL, rtol=0), f"plane {p} (window at {s})"
        # the comparison can fail: the whole-volume U-Net on all D planes differs from the windowed scores
        assert not torch.allclose(got, whole(vol), atol=1e-6)
    assert len(starts) >= 2


@pytest.mark.parametrize("chunks", [[1] * 40, [3] * 13 + [1], [16, 16, 8], [40], [7, 20, 13]])
def test_streaming_equals_all_at_once(chunks):
    windowed, _ = _nets(window=16, stride=8)
    vol = _volume(sum(chunks))
    with torch.no_grad():
        want = windowed(vol)
        state, pieces, start = windowed.initial_state(vol[:, :, 0]), [], 0
        for c in chunks:
            scores, state = windowed.step_chunk(vol[:, :, start : start + c], state)
            pieces.append(scores)
            start += c
        pieces.append(windowed.finish(state))
    got = torch.cat(pieces, 1)
    assert got.shape == want.shape
    assert torch.allclose(got, want, atol=ATOL, rtol=0)


def test_buffer_does_not_grow_with_depth():
    """The state after a long sweep holds the same tensors as after a short one (window + a chunk of planes)."""
    windowed, _ = _nets(window=16, stride=8)

    def state_elements(D: int, chunk: int = 4) -> int:
        vol = _volume(D)
        state, largest = windowed.initial_state(vol[:, :, 0]), 0
        with torch.no_grad():
            for s in range(0, D, chunk):
                _, state = windowed.step_chunk(vol[:, :, s : s + chunk].clone(), state)
                largest = max(largest, state.planes.numel() + state.pending.numel() if state.pending is not None
                              else state.planes.numel())
        return largest

    assert state_elements(96) == state_elements(384) == C * 16 * H * W + 16 * H * W


def test_engine_matches_full_volume_reference(plane_scene):
    """cnn3d-window through the depth engine (streaming) = the model's full-volume scores' winner and softmax."""
    from rmvsnet.geometry import depth_hypotheses
    from rmvsnet.inference import infer

    torch.manual_seed(0)
    model = RMVSNet("cnn3d-window", cnn3d_base_channels=2, cnn3d_window=8, cnn3d_stride=4)
    randomize_batchnorm(model)
    model = model.double().eval()
    s = plane_scene
    images, K, E = s.images[:, :3], s.K[:, :3], s.E[:, :3]
    depths = depth_hypotheses(s.depth_min, s.depth_max, 21)
    with torch.no_grad():
        logits = model(images, K, E, depths)[0]  # (1, D, h, w), ascending
    acc = StreamingWinnerTakeAll()
    acc.update(logits, torch.arange(21))
    best, index, lse = acc.result()
    for direction in ("forward", "backward"):
        out = infer(model, images, K, E, depths, backend="torch", chunk=3, direction=direction)
        ref = model.infer(images, K, E, depths, chunk=5, direction=direction)
        for o in (out, ref):
            assert_same_winner(o["index"], index, logits, 1e-9, f"window {direction}")  # float64: near-ties only
            assert torch.allclose(o["prob"], torch.exp(best - lse), atol=1e-9, rtol=0)


def test_loads_the_cnn3d_weights():
    """The window is applied at test time to the network trained on whole volumes: cnn3d's shipped weights load
    into cnn3d-window (CLI and benchmarks; Lightning's ``init_weights: shipped`` loads as the last line does),
    tensor for tensor."""
    from rmvsnet.models import build_model
    from rmvsnet.weights import load_pretrained, load_state_into, shipped_path

    whole, windowed = load_pretrained("cnn3d").state_dict(), load_pretrained("cnn3d-window").state_dict()
    model = build_model("cnn3d-window")
    trained = load_state_into(model, shipped_path("cnn3d-window"), "cnn3d-window").state_dict()
    assert set(whole) == set(windowed) == set(trained)
    for k, v in whole.items():
        assert torch.equal(v, windowed[k]) and torch.equal(v, trained[k]), k  # the same stored tensors, copied


def test_tiles_are_refused():
    """The U-Net's stride-2 grids and border padding depend on where a crop starts: no tiled sweep."""
    from rmvsnet.errors import InputError
    from rmvsnet.inference import infer

    model = RMVSNet("cnn3d-window", cnn3d_base_channels=2).eval()
    images = torch.rand(1, 2, 3, 32, 32)
    K = torch.tensor([[32.0, 0, 15.5], [0, 32.0, 15.5], [0, 0, 1]]).expand(1, 2, 3, 3)
    E = torch.eye(4).repeat(1, 2, 1, 1)
    E[0, 1, 0, 3] = 0.1
    with pytest.raises(InputError, match="cannot be tiled"):
        infer(model, images, K, E, torch.linspace(1, 2, 4)[None], tile=16)
