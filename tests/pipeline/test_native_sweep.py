"""The native backend against the torch backend (the reference): the fused variance cost against
``variance_cost`` (float64: to 1e-12; float32: against the float64 reference), the ConvGRU step against
``GRURegularizer.step_chunk``, whole sweeps (random weights in float64, the shipped GRU in float32),
channels-last features, the build cache and the fallback when the kernels are switched off. Each
comparison prints its largest difference (:mod:`_engine_agree`)."""

from __future__ import annotations

import math
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from _engine_agree import assert_close, assert_winners_agree
from test_tiling import one_thread, random_model, ring_rig  # noqa: F401 - the same rigs, models, 1 thread

from rmvsnet import native
from rmvsnet.geometry import depth_hypotheses, intrinsics_crop, intrinsics_scale
from rmvsnet.inference import NativeBackend, TorchBackend, infer, source_window, sweep_features, tiled_features
from rmvsnet.inference.native_step import NativeGRUStep, channels_last_view, native_cost
from rmvsnet.models import GRURegularizer
from rmvsnet.models.cost import variance_cost
from rmvsnet.weights import load_pretrained

pytestmark = pytest.mark.skipif(not native.available(), reason=f"native kernels: {native.disabled_reason()}")

REPO = Path(__file__).resolve().parents[2]


def rig(num_views: int, h: int, w: int, seed: int = 0, dtype=torch.float64, baseline: float = 0.3):
    """Random features (N, C, h, w) and an inward-looking rig at feature resolution whose sources see
    the planes only partly (samples outside the sources exercise the zero rule)."""
    g = torch.Generator().manual_seed(seed)
    feats = torch.randn(num_views, 32, h, w, generator=g, dtype=dtype)
    f = 1.1 * w
    K = torch.tensor([[f, 0, (w - 1) / 2], [0, f, (h - 1) / 2], [0, 0, 1.0]], dtype=dtype).repeat(num_views, 1, 1)
    E = torch.eye(4, dtype=dtype).repeat(num_views, 1, 1)
    for v in range(1, num_views):
        a = 2 * math.pi * v / (num_views - 1)
        E[v, 0, 3], E[v, 1, 3] = baseline * math.cos(a), baseline * math.sin(a)
        c, s = math.cos(0.05 * v), math.sin(0.05 * v)  # a small rotation about y
        E[v, 0, 0], E[v, 0, 2], E[v, 2, 0], E[v, 2, 2] = c, s, -s, c
    return feats, K, E


def torch_cost(feats, K, E, depths):
    """variance_cost as (P, h, w, C)."""
    return variance_cost(feats[None], K[None], E[None], depths[None])[0].permute(1, 2, 3, 0)


@pytest.mark.parametrize("channels", [32, 7])
def test_cost_equals_variance_cost_float64(channels):
    feats, K, E = rig(4, 13, 17, seed=1)
    feats = feats[:, :channels]
    depths = torch.tensor([0.6, 1.0, 1.7, 3.0, 8.0], dtype=torch.float64)
    want = torch_cost(feats, K, E, depths)
    nhwc = feats.permute(0, 2, 3, 1).contiguous().permute(0, 3, 1, 2)
    out = torch.empty(5, 13, 17, channels, dtype=torch.float64)
    got = native_cost(nhwc[0], [nhwc[v] for v in range(1, 4)], K[0], E[0], list(K[1:]), list(E[1:]), depths, out)
    assert got.shape == (5, channels, 13, 17) and got.is_contiguous(memory_format=torch.channels_last)
    assert_close(got.permute(0, 2, 3, 1), want, 1e-12, "native cost vs variance_cost, float64")
    # the rig leaves part of each source out of view: the zero rule is exercised, and not everywhere
    lone = (want == 0).all(-1)
    assert not lone.all()


def test_cost_behind_the_source_is_zero():
    """A source camera looking away: every sample is behind it, the cost is the reference alone's variance."""
    feats, K, E = rig(2, 9, 11, seed=2)
    E[1, :3, :3] = torch.diag(torch.tensor([1.0, -1.0, -1.0], dtype=torch.float64))  # 180° about x
    depths = torch.tensor([1.0, 2.0], dtype=torch.float64)
    nhwc = feats.permute(0, 2, 3, 1).contiguous().permute(0, 3, 1, 2)
    out = torch.empty(2, 9, 11, 32, dtype=torch.float64)
    got = native_cost(nhwc[0], [nhwc[1]], K[0], E[0], [K[1]], [E[1]], depths, out).permute(0, 2, 3, 1)
    ref = feats[0].permute(1, 2, 0)
    assert torch.allclose(got, (ref * ref / 2 - (ref / 2) ** 2).expand(2, 9, 11, 32), atol=1e-12)
    assert torch.allclose(got, torch_cost(feats, K, E, depths), atol=1e-12)


def test_cost_float32_against_float64():
    feats, K, E = rig(5, 30, 40, seed=3)
    depths = torch.linspace(0.8, 4.0, 7, dtype=torch.float64)
    want = torch_cost(feats, K, E, depths)
    f32 = feats.float().permute(0, 2, 3, 1).contiguous().permute(0, 3, 1, 2)
    out = torch.empty(7, 30, 40, 32)
    got = native_cost(f32[0], [f32[v] for v in range(1, 5)], K[0].float(), E[0].float(), list(K[1:].float()),
                      list(E[1:].float()), depths.float(), out)
    assert_close(got.permute(0, 2, 3, 1), want, 1e-5 * float(want.abs().max()), "native cost float32 vs float64")


def test_cost_on_source_windows():
    """Windows of the sources (strided views, cropped intrinsics), as the tiled sweep passes them."""
    feats, K, E = rig(3, 24, 32, seed=4)
    depths = torch.tensor([1.0, 1.3, 2.0], dtype=torch.float64)
    crop = (5, 17, 9, 25)
    y0, y1, x0, x1 = crop
    nhwc = feats.permute(0, 2, 3, 1).contiguous().permute(0, 3, 1, 2)
    srcs, Ks = [], []
    for v in (1, 2):
        sy0, sy1, sx0, sx1 = source_window(K[0], E[0], K[v], E[v], depths, crop, (24, 32))
        assert (sy1 - sy0, sx1 - sx0) != (24, 32)  # a real window
        srcs.append(nhwc[v, :, sy0:sy1, sx0:sx1])
        Ks.append(intrinsics_crop(K[v], sx0, sy0))
    out = torch.empty(3, y1 - y0, x1 - x0, 32, dtype=torch.float64)
    got = native_cost(nhwc[0, :, y0:y1, x0:x1], srcs, intrinsics_crop(K[0], x0, y0), E[0], Ks, list(E[1:]), depths, out)
    want = torch_cost(feats, K, E, depths)[:, y0:y1, x0:x1]
    assert_close(got.permute(0, 2, 3, 1), want, 1e-12, "native cost on windows")


def test_kernels_reject_wrong_layouts():
    planar = torch.randn(32, 6, 7)
    with pytest.raises(ValueError, match="channels-last"):
        native.variance_cost_nhwc(planar, [planar], torch.eye(3).expand(1, 1, 3, 3), torch.empty(1, 6, 7, 32))
    cl = torch.channels_last
    g = torch.randn(1, 8, 5, 5)  # planar, 8 channels: not channels-last
    h = torch.randn(1, 4, 5, 5).contiguous(memory_format=cl)
    rh = torch.randn(1, 4, 5, 5).contiguous(memory_format=cl)
    with pytest.raises(ValueError, match="channels-last"):
        native.gru_gates_(g, h, rh, rh)
    with pytest.raises(ValueError, match=r"\(1, 8, 5, 5\)"):  # g must have 2K channels
        native.gru_gates_(h, h, rh, rh)
    with pytest.raises(ValueError, match="at most 2"):
        native.gru_blend_(h, h, h, (rh, rh, rh))
    with pytest.raises(ValueError, match="float32/float64"):
        native.variance_cost_nhwc(planar.half(), [], torch.empty(0, 1, 3, 3), torch.empty(1, 6, 7, 32).half())


def test_copy_channels_between_slices():
    cl = torch.channels_last
    src = torch.randn(1, 24, 5, 7, dtype=torch.float64).contiguous(memory_format=cl)
    dst = torch.zeros(1, 20, 5, 7, dtype=torch.float64).contiguous(memory_format=cl)
    native.copy_channels_(dst[:, 4:16], src[:, 8:20])
    want = torch.zeros_like(dst)
    want[:, 4:16] = src[:, 8:20]
    assert torch.equal(dst, want)
    with pytest.raises(ValueError, match="dst"):
        native.copy_channels_(dst[:, :5], src[:, :4])


def test_activations_match_torch_over_the_range():
    """gates/blend on float32 values from −100 to 100 and NaN: σ and tanh to 1e-6 absolute, NaN propagates."""
    x = torch.linspace(-100, 100, 4001)
    x[7] = float("nan")
    n = x.numel()
    cl = torch.channels_last
    g = torch.stack([x, x.flip(0)], 0).reshape(1, 2, 1, n).contiguous(memory_format=cl)  # K = 1: [r, u]
    h = torch.full((1, 1, 1, n), 0.5).contiguous(memory_format=cl)
    xh = torch.zeros(1, 2, 1, n).contiguous(memory_format=cl)
    native.gru_gates_(g, h, xh[:, 1:], g[:, 1:])  # r·h into xh's state slot, u over g's u half
    r, u = torch.sigmoid(x), torch.sigmoid(x.flip(0))
    assert torch.allclose(xh[0, 1, 0], r * 0.5, atol=1e-6, equal_nan=True)
    assert torch.allclose(g[0, 1, 0], u, atol=1e-6, equal_nan=True)
    c = x.reshape(1, 1, 1, n).contiguous(memory_format=cl)
    native.gru_blend_(c, g[:, 1:], h, (xh[:, 1:],))
    assert torch.allclose(xh[:, 1:], h, rtol=0, atol=0, equal_nan=True)
    want = u * 0.5 + (1 - u) * torch.tanh(x)
    assert torch.allclose(h[0, 0, 0], want, atol=1e-6, equal_nan=True)
    nan = torch.zeros(n, dtype=torch.bool)
    nan[[7, n - 8]] = True  # where c or u is NaN
    assert torch.equal(torch.isnan(h[0, 0, 0]), nan)


@pytest.mark.parametrize("split", [None, [True, True, True], [False, False, False]])
@pytest.mark.parametrize("dtype,atol", [(torch.float64, 1e-12), (torch.float32, 2e-5)])
def test_gru_step_equals_step_chunk(dtype, atol, split):
    torch.manual_seed(0)
    reg = GRURegularizer().to(dtype).eval()
    with torch.no_grad():  # a stronger recurrence than the default init, so the state matters
        for cell in reg.cells:
            cell.gates.weight.mul_(3)
            cell.candidate.weight.mul_(3)
    cost = torch.rand(7, 32, 11, 14, dtype=dtype) * 2
    with torch.no_grad():
        step = NativeGRUStep(reg, 11, 14, dtype, chunk=4, split=split)
        cl = cost.contiguous(memory_format=torch.channels_last)
        got = torch.cat([step(cl[:4]), step(cl[4:])], 1)
        state = reg.initial_state(cost[:1])
        want1, state = reg.step_chunk(cost[:4].transpose(0, 1)[None], state)
        want2, state = reg.step_chunk(cost[4:].transpose(0, 1)[None], state)
    want = torch.cat([want1, want2], 1)
    assert_close(got, want, atol, f"native GRU step {dtype} split={split}")
    assert (want[:, 1:] - want[:, :1]).abs().max() > 1e-2  # the state did change the scores
    for a, b in zip(step.state, state, strict=True):
        assert torch.allclose(a, b, rtol=0, atol=atol)


def test_channels_last_features_equal_planar():
    model = random_model(1)
    images, _, _ = ring_rig(2, 64, 48)
    with torch.no_grad():
        planar = tiled_features(model, images)
    cl = tiled_features(model, images, channels_last=True)
    assert cl[0, 0].stride(0) == 1  # channels innermost
    assert_close(cl, planar, 1e-12, "channels-last features, float64")
    tiles = tiled_features(model, images, feature_tile=16, channels_last=True)
    assert_close(tiles, planar, 1e-12, "channels-last tiled features, float64")
    # float32: oneDNN's conv with the ReLU fused (a different code path from float64's conv + relu_)
    model32, images32 = model.float(), images.float()
    with torch.no_grad():
        planar32 = tiled_features(model32, images32)
        cl32 = tiled_features(model32, images32, channels_last=True)
    assert torch.allclose(cl32, planar32, rtol=0, atol=1e-5 * float(planar32.abs().max()))
    assert torch.allclose(cl32.double(), planar, rtol=0, atol=1e-5 * float(planar.abs().max()))


@pytest.mark.parametrize("regularizer", ["gru", "spatial"])
@pytest.mark.parametrize("direction", ["forward", "backward"])
def test_sweep_native_equals_torch_float64(regularizer, direction):
    model = random_model(2, regularizer=regularizer)
    images, K, E = ring_rig(4, 96, 64, seed=5)
    depths = depth_hypotheses(1.0, 3.0, 12).double()[0]
    with torch.no_grad():
        feats = tiled_features(model, images)[0]
        K_feat = intrinsics_scale(K[0], 0.25)
        crop = (2, 14, 3, 21)
        want = sweep_features(model, feats, K_feat, E[0], depths, TorchBackend(), direction, 5, crop)
        got = sweep_features(model, channels_last_view_all(feats), K_feat, E[0], depths, NativeBackend(), direction,
                             5, crop)
    same = (got[1] == want[1]).double().mean().item()
    print(f"native vs torch sweep, float64: same plane at {same:.5f} of the pixels")
    assert same >= 0.995 and int((got[1] - want[1]).abs().max()) <= 1
    assert_close(got[0], want[0], 1e-10, "best score")
    assert_close(got[2], want[2], 1e-10, "log-sum-exp")


def channels_last_view_all(feats: torch.Tensor) -> torch.Tensor:
    return torch.stack([channels_last_view(f) for f in feats]).permute(0, 2, 3, 1).contiguous().permute(0, 3, 1, 2)


def test_shipped_gru_native_matches_torch_float32(tmp_path):
    """The shipped weights in float32 on a generated scene: the winner agrees on >= 99.5 % of pixels and the
    winner's probability to 1e-4 where it agrees."""
    import numpy as np

    from rmvsnet.data.scene import Scene
    from rmvsnet.data.synthetic import generate_scene

    root = generate_scene(tmp_path / "s", seed=9100, num_views=4, size=(160, 128), kind="ring", num_depth=48,
                          gt_points=100)
    scene = Scene.from_folder(root)
    views = [scene.load_view(v, with_depth=False, num_depth=48) for v in scene.ids[:4]]
    images = torch.from_numpy(np.stack([v.image for v in views])).permute(0, 3, 1, 2)[None].float()
    K = torch.from_numpy(np.stack([v.K for v in views]))[None].float()
    E = torch.from_numpy(np.stack([v.E for v in views]))[None].float()
    depths = depth_hypotheses(views[0].depth_min, views[0].depth_max, 48).float()
    model = load_pretrained("gru").eval()
    timings: dict[str, float] = {}
    with torch.no_grad():
        fast = infer(model, images, K, E, depths, backend="native", timings=timings)
        slow = infer(model, images, K, E, depths, backend="torch")
    assert timings["native"] == 1.0
    assert_winners_agree(fast, slow, prob_atol=1e-4, label="shipped GRU, native vs torch, float32")


def run_python(code: str, **env) -> subprocess.CompletedProcess:
    full = {**os.environ, "PYTHONPATH": str(REPO), **env}
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=full, timeout=300)


def test_switched_off_falls_back_to_torch():
    code = ("import torch; from rmvsnet import native; from rmvsnet.inference import infer;"
            "from rmvsnet.models import RMVSNet; m = RMVSNet().eval(); t = {};"
            "K = torch.tensor([[32.0, 0, 15.5], [0, 32.0, 15.5], [0, 0, 1]]).expand(1, 2, 3, 3);"
            "E = torch.eye(4).repeat(1, 2, 1, 1); E[0, 1, 0, 3] = 0.1;"
            "infer(m, torch.rand(1, 2, 3, 32, 32), K, E, torch.linspace(1, 2, 3)[None], timings=t);"
            "print(native.available(), native.disabled_reason(), t['native']);"
            "f = torch.zeros(1, 4, 4, 32).permute(0, 3, 1, 2)[0]\n"
            "try: native.variance_cost_nhwc(f, [f], torch.zeros(1, 1, 3, 3), torch.empty(1, 4, 4, 32))\n"
            "except RuntimeError as e: print(e)")
    proc = run_python(code, RMVSNET_NATIVE="0")
    assert proc.returncode == 0, proc.stderr
    first, second = proc.stdout.splitlines()
    assert first.split() == ["False", "disabled", "by", "RMVSNET_NATIVE", "0.0"]
    assert second == "rmvsnet native kernels: disabled by RMVSNET_NATIVE"


def test_builds_into_a_fresh_cache(tmp_path):
    proc = run_python("from rmvsnet import native; print(native.available(), native.library_path())",
                      RMVSNET_CACHE_DIR=str(tmp_path))
    assert proc.returncode == 0, proc.stderr
    ok, path = proc.stdout.split()
    assert ok == "True" and Path(path).is_file() and Path(path).parent.parent == tmp_path
    assert sorted(p.name for p in Path(path).parent.iterdir()) == [Path(path).name]  # no temp files left
    # a broken compiler: a warning, the torch path, no library written
    other = tmp_path / "other"
    proc = run_python("from rmvsnet import native; print(native.available())", RMVSNET_CACHE_DIR=str(other),
                      CC="/nonexistent/cc")
    assert proc.returncode == 0 and proc.stdout.strip() == "False"
    assert "native kernels unavailable" in proc.stderr
    assert not any(other.rglob("*.so"))
