"""The engine's tiled streaming inference against the untiled model, the receptive-field rule against brute
force, the source windows against every sample, and the memory model's budget logic. Results of different
code paths are compared with stated tolerances (:mod:`_engine_agree`), each printing its largest difference."""

from __future__ import annotations

import pytest
import torch
from _engine_agree import assert_close, assert_winners_agree
from _rigs import one_thread, ring_rig  # noqa: F401 - one_thread is autouse

from rmvsnet.errors import InputError
from rmvsnet.geometry import depth_hypotheses, homography_source_coords, intrinsics_scale, plane_sweep_homographies
from rmvsnet.inference import (
    DEFAULT_DIRECTION,
    choose_tile,
    estimate_memory_bytes,
    exact_overlap,
    feature_receptive_field,
    infer,
    regularizer_receptive_radius,
    source_window,
    tile_grid,
    tiled_features,
)
from rmvsnet.models import GRURegularizer, RMVSNet


def tiled_infer(model, images, K, E, depths, **kw):
    """The engine on the torch backend (the reference backend; the native one is compared in
    test_native_sweep.py)."""
    kw.setdefault("backend", "torch")
    return infer(model, images, K, E, depths, **kw)


def random_model(seed: int = 0, **kw) -> RMVSNet:
    torch.manual_seed(seed)
    model = RMVSNet(**kw).double()
    with torch.no_grad():  # non-trivial BatchNorm statistics, so eval mode is not the identity
        for m in model.modules():
            if isinstance(m, torch.nn.BatchNorm2d):
                m.running_mean.uniform_(-0.2, 0.2)
                m.running_var.uniform_(0.5, 1.5)
    return model.eval()


# ------------------------------------------------------------------------------------ receptive field
def test_feature_receptive_field_is_tight():
    """Perturbing one input pixel changes features exactly within the computed radius (brute force)."""
    model = random_model()
    radius, stride = feature_receptive_field(model.feature_net)
    assert (radius, stride) == (20, 4)
    H = W = 4 * 24
    x = torch.rand(1, 1, 3, H, W, dtype=torch.float64)
    base = model.feature_net.layers(x[0])  # skip the global standardisation: a local perturbation test
    py = px = 48
    x2 = x.clone()
    x2[..., py, px] += 1.0
    diff = (model.feature_net.layers(x2[0]) - base).abs().amax(1)[0]  # (h, w)
    ys, xs = torch.nonzero(diff > 0, as_tuple=True)
    # feature pixel i is centred on input pixel 4i: it sees input pixels 4i - 20 .. 4i + 20
    dist = torch.maximum((4 * ys - py).abs(), (4 * xs - px).abs())
    assert int(dist.max()) == radius
    i = torch.arange(diff.shape[0])
    reach = (4 * i - py).abs() <= radius
    assert bool((diff[reach][:, reach] > 0).all())  # every feature pixel within the radius does change


@pytest.mark.parametrize("num_depth", [1, 2, 3])
def test_regularizer_receptive_radius_is_tight(num_depth):
    """Brute force: perturb one cost pixel at each plane, the union of changed scores (all planes) has
    Chebyshev radius exactly the computed one."""
    torch.manual_seed(1)
    reg = GRURegularizer().double().eval()
    R = regularizer_receptive_radius(reg, num_depth)
    assert R == (5 if num_depth == 1 else 2 * num_depth + 5)
    size = 2 * R + 7
    c = size // 2
    volume = torch.randn(1, 32, num_depth, size, size, dtype=torch.float64)
    with torch.no_grad():
        base = reg(volume)
        reach = 0
        for plane in range(num_depth):
            v2 = volume.clone()
            v2[0, :, plane, c, c] += 1.0
            changed = ((reg(v2) - base).abs() > 0).any(1)[0]  # (h, w), over all planes
            ys, xs = torch.nonzero(changed, as_tuple=True)
            reach = max(reach, int(torch.maximum((ys - c).abs(), (xs - c).abs()).max()))
    assert reach == R


def test_chunked_gru_step_equals_plane_steps():
    """GRURegularizer.step_chunk (reduce conv batched over the chunk, the negation folded in, channels_last)
    against the plain per-plane step, twice in a row (the state carries over), float64."""
    torch.manual_seed(2)
    reg = GRURegularizer().double().eval()
    cost = torch.rand(1, 32, 3, 9, 11, dtype=torch.float64)

    def plane_steps(volume, state):
        scores = []
        for j in range(volume.shape[2]):
            score, state = reg.step(volume[:, :, j], state)
            scores.append(score)
        return torch.stack(scores, 1), state

    with torch.no_grad():
        state = reg.initial_state(cost[:, :, 0])
        want1, s1 = plane_steps(cost, state)
        want2, _ = plane_steps(cost.flip(2), s1)
        got1, t1 = reg.step_chunk(cost, state)
        got2, _ = reg.step_chunk(cost.flip(2), t1)
    assert_close(got1, want1, 1e-12, "first chunk")
    assert_close(got2, want2, 1e-12, "second chunk")


# ------------------------------------------------------------------------------------ features and windows
def test_tiled_features_equal_untiled():
    model = random_model()
    images, _, _ = ring_rig(2, 96, 72)
    full = model.features(images)
    for tile in (16, 28, 40):
        assert_close(tiled_features(model, images, feature_tile=tile), full, 1e-12, f"feature tile {tile}")


def test_source_window_contains_every_valid_sample():
    images, K, E = ring_rig(3, 160, 128)
    K_feat = intrinsics_scale(K[0], 0.25)
    depths = depth_hypotheses(0.6, 3.0, 17)[0]
    h, w = 32, 40
    for crop in [(0, 8, 0, 8), (10, 22, 15, 31), (24, 32, 30, 40)]:
        y0, y1, x0, x1 = crop
        for v in (1, 2):
            sy0, sy1, sx0, sx1 = source_window(K_feat[0], E[0, 0], K_feat[v], E[0, v], depths, crop, (h, w))
            H = plane_sweep_homographies(K_feat[:1], E[0, :1], K_feat[v : v + 1], E[0, v : v + 1], depths[None])
            coords, z = homography_source_coords(H, h, w)
            u, vv = coords[0, :, y0:y1, x0:x1, 0], coords[0, :, y0:y1, x0:x1, 1]
            valid = (z[0, :, y0:y1, x0:x1] > 1e-6) & (u >= 0) & (u <= w - 1) & (vv >= 0) & (vv <= h - 1)
            assert valid.any()
            # both bilinear neighbours with non-zero weight lie inside the window
            assert bool((u[valid].floor() >= sx0).all()) and bool((u[valid].ceil() <= sx1 - 1).all())
            assert bool((vv[valid].floor() >= sy0).all()) and bool((vv[valid].ceil() <= sy1 - 1).all())
            assert (sy1 - sy0) * (sx1 - sx0) < h * w  # a real bound, not the whole map


def test_source_window_behind_camera_is_whole_map():
    K = torch.tensor([[8.0, 0, 7.5], [0, 8.0, 7.5], [0, 0, 1]], dtype=torch.float64)
    E_src = torch.eye(4, dtype=torch.float64)
    E_src[2, 3] = -5.0  # the source camera sits 5 units in front of the reference: near planes are behind it
    window = source_window(K, torch.eye(4, dtype=torch.float64), K, E_src, torch.tensor([1.0, 8.0]).double(),
                           (0, 4, 0, 4), (16, 16))
    assert window == (0, 16, 0, 16)


def test_tile_grid_partitions_the_grid():
    cover = torch.zeros(11, 13, dtype=torch.long)
    for t in tile_grid(11, 13, 4, 2):
        cover[t.y0 : t.y1, t.x0 : t.x1] += 1
        assert t.cy0 <= t.y0 and t.cy1 >= t.y1 and t.cx0 <= t.x0 and t.cx1 >= t.x1
        assert t.cy0 == max(0, t.y0 - 2) and t.cx1 == min(13, t.x1 + 2)
    assert bool((cover == 1).all())


# ------------------------------------------------------------------------------------ tiled vs untiled
@pytest.mark.parametrize("direction", ["forward", "backward"])
def test_tiled_equals_untiled_with_exact_overlap(direction):
    """Overlap = the exact receptive radius: equal to rounding (float64), crops strictly inside the image."""
    D = 3
    model = random_model()
    images, K, E = ring_rig(3, 192, 160)
    depths = depth_hypotheses(0.8, 3.0, D)
    ref = model.infer(images, K, E, depths, direction=direction, chunk=2)
    overlap = exact_overlap(model, D)
    assert overlap == 4 * 11
    tiles = list(tile_grid(40, 48, 8, overlap // 4))
    assert any(t.cx0 > 0 and t.cx1 < 48 and t.cy0 > 0 and t.cy1 < 40 for t in tiles)  # some crops are interior
    out = tiled_infer(model, images, K, E, depths, tile=32, overlap=overlap, chunk=2, direction=direction)
    assert_winners_agree(out, ref, prob_atol=1e-12, label=f"tiled vs untiled, {direction}")


def test_small_overlap_is_not_exact_and_default_is_close():
    """Below the receptive radius tiles differ (the rule is not vacuous); a moderate overlap already agrees
    to the stated tolerance on this rig."""
    D = 3
    model = random_model()
    images, K, E = ring_rig(3, 192, 160)
    depths = depth_hypotheses(0.8, 3.0, D)
    ref = model.infer(images, K, E, depths, direction=DEFAULT_DIRECTION)
    # the influence at the edge of the receptive field is tiny (products of many weights): 3 feature px
    # inside it the difference is ~1e-12 here, far above float64 rounding (~1e-16)
    short = tiled_infer(model, images, K, E, depths, tile=32, overlap=exact_overlap(model, D) - 12)
    assert (short["prob"] - ref["prob"]).abs().max() > 1e-13
    near = tiled_infer(model, images, K, E, depths, tile=32, overlap=32)
    assert_winners_agree(near, ref, prob_atol=1e-4, min_same=0.999, label="overlap 32")


def test_one_tile_and_budget_paths_match_infer():
    model = random_model(regularizer="spatial")  # non-recurrent: exact overlap is D-independent
    images, K, E = ring_rig(2, 64, 48)
    depths = depth_hypotheses(0.8, 3.0, 5)
    ref = model.infer(images, K, E, depths)
    # a budget between the estimates of 16-px tiles and of one tile (float64, the spatial model's overlap)
    est = [estimate_memory_bytes(48, 64, 2, 5, 4, t, exact_overlap(model, 5), element_size=8) for t in (16, None)]
    budget = (est[0] + est[1]) / 2e9
    assert choose_tile(48, 64, 2, 5, 4, budget, exact_overlap(model, 5), element_size=8) < 64
    for kw in ({}, {"max_memory_gb": budget}, {"tile": 16}):
        out = tiled_infer(model, images, K, E, depths, **kw)  # default overlap = exact for spatial (3 convs)
        assert_winners_agree(out, ref, prob_atol=1e-12, label=f"spatial {kw}")


def test_bad_inputs():
    model = random_model()
    images, K, E = ring_rig(2, 64, 48)
    depths = depth_hypotheses(0.8, 3.0, 4)
    with pytest.raises(InputError, match="eval"):
        tiled_infer(model.train(), images, K, E, depths)
    model.eval()
    with pytest.raises(InputError, match="multiples of 4"):
        tiled_infer(model, images[..., :46], K, E, depths)
    with pytest.raises(InputError, match="streaming"):
        tiled_infer(RMVSNet(regularizer="cnn3d").eval(), images.float(), K, E, depths, tile=16)
    with pytest.raises(InputError, match="does not fit"):
        tiled_infer(model, images, K, E, depths, max_memory_gb=1e-6)


# ------------------------------------------------------------------------------------ memory model
def test_memory_estimate_is_monotonic():
    H, W, N = 4000, 6000, 5
    by_tile = [estimate_memory_bytes(H, W, N, 256, 4, t) for t in (64, 128, 256, 512, 1024, 2048)]
    assert all(a < b for a, b in zip(by_tile, by_tile[1:], strict=False))
    by_chunk = [estimate_memory_bytes(H, W, N, 256, c, 4096, feature_tile=256) for c in (1, 2, 4, 8)]  # sweep-bound
    assert all(a < b for a, b in zip(by_chunk, by_chunk[1:], strict=False))
    tiled = [estimate_memory_bytes(H, W, N, 256, c, 512) for c in (1, 2, 4, 8)]  # the feature tile may dominate
    assert all(a <= b for a, b in zip(tiled, tiled[1:], strict=False))
    by_views = [estimate_memory_bytes(H, W, n, 256, 4, 512) for n in (2, 3, 5, 10)]
    assert all(a < b for a, b in zip(by_views, by_views[1:], strict=False))
    by_size = [estimate_memory_bytes(h, w, N, 256, 4, 512) for h, w in ((600, 800), (1200, 1600), (4000, 6000))]
    assert all(a < b for a, b in zip(by_size, by_size[1:], strict=False))
    # streaming: D only adds its homographies
    assert estimate_memory_bytes(H, W, N, 1024, 4, 512) - estimate_memory_bytes(H, W, N, 256, 4, 512) < 1e5
    # the untiled sweep is the largest
    assert estimate_memory_bytes(H, W, N, 256, 4, None) >= by_tile[-1]


@pytest.mark.parametrize("budget", [3.0, 4.5, 6.0])
def test_auto_tile_respects_budget(budget):
    H, W, N, D, chunk = 4000, 6000, 5, 256, 4
    tile = choose_tile(H, W, N, D, chunk, budget)
    assert tile is not None and tile % 4 == 0
    assert estimate_memory_bytes(H, W, N, D, chunk, tile) <= budget * 1e9
    assert estimate_memory_bytes(H, W, N, D, chunk, tile + 4) > budget * 1e9  # the largest that fits
    assert choose_tile(120, 160, 3, 64, 4, budget) is None  # a small image fits as one tile
    assert choose_tile(H, W, N, D, chunk, 12.0) is None  # with 12 GB, 6000x4000 fits untiled (by the model)


@pytest.mark.slow
def test_compiled_step_matches_eager():
    """torch.compile of the model's own GRU step: the same winners and probabilities (float32)."""
    torch.manual_seed(0)
    model = RMVSNet().eval()
    images, K, E = ring_rig(2, 64, 48)
    images, K, E = images.float(), K.float(), E.float()
    depths = depth_hypotheses(0.8, 3.0, 6).float()
    # one sweep: the mean of an untrained GRU's two sweeps is flat across planes (top-two gaps ~1e-10, below
    # float32's rounding), so "both" would compare ties; the compiled step is the same in either sweep
    eager = tiled_infer(model, images, K, E, depths, direction="forward")
    compiled = tiled_infer(model, images, K, E, depths, compile_step=True, direction="forward")
    assert_winners_agree(compiled, eager, prob_atol=1e-5, min_same=0.99, label="compiled vs eager")
