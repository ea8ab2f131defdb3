"""The refinement's optimiser (rmvsnet.pipeline.refine): the analytic loop against the autograd loop, the
energy falls, the clamp holds, end-to-end gradients against central differences, batching, resolutions, scale
invariance, and the error falls from a plane-snapped GT on a generated scene."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from _cameras import look_at

from rmvsnet.errors import InputError
from rmvsnet.geometry import depth_hypotheses, intrinsics_scale, nearest_hypothesis_index
from rmvsnet.pipeline.refine import (
    RefinementConfig,
    RefinementInputs,
    _depth_edges,
    _jump_start,
    _prepare,
    _upsample_edges,
    _upsample_valid,
    _valid_up,
    refine,
    refinement_energy,
)

# ----------------------------------------------------------------------------------------------
# A textured slanted plane rendered analytically (inverse mapping, band-limited texture)


def _plane_views(W=32, H=24, S=2, seed=0, baseline=0.5, K_scale=1.0):
    """Reference + S sources of the plane n·X = c: images (1, C, H, W) / (1, S, C, H, W) in [0, 1],
    GT reference depth (1, H, W), K (1, 3, 3) / (1, S, 3, 3), E (1, 4, 4) / (1, S, 4, 4); float64."""
    rng = np.random.default_rng(seed)
    f = 1.2 * W
    K = np.array([[f, 0, (W - 1) / 2], [0, f, (H - 1) / 2], [0, 0, 1.0]])
    target = np.array([0.0, 0.0, 4.0])
    E_ref = look_at([0, 0, 0], target)
    E_src = []
    for i in range(S):
        a = 2 * np.pi * i / S + 0.3
        E_src.append(look_at([baseline * np.cos(a), baseline * np.sin(a), 0.1], target))
    n = np.array([0.3, -0.2, -1.0])
    n /= np.linalg.norm(n)
    c = n @ target
    a_ax = np.cross(n, [0.0, 1.0, 0.0])
    a_ax /= np.linalg.norm(a_ax)
    b_ax = np.cross(n, a_ax)
    freq = rng.normal(size=(10, 2))
    freq /= np.linalg.norm(freq, axis=1, keepdims=True)
    wl = np.exp(rng.uniform(np.log(0.35), np.log(1.2), 10))  # ≥ ~4 px at this size and distance
    freq = freq / wl[:, None]
    phase = rng.uniform(0, 2 * np.pi, (10, 3))

    def render(E, Kc, w, h):
        R, t = E[:3, :3], E[:3, 3]
        C = -R.T @ t
        u, v = np.meshgrid(np.arange(w), np.arange(h))
        rays = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(Kc).T @ R  # world directions, cam z = 1
        s = (c - n @ C) / (rays @ n)
        X = C + s[..., None] * rays
        st = np.stack([X @ a_ax, X @ b_ax], -1)
        img = 0.5 + 0.4 * np.sin(2 * np.pi * (st @ freq.T)[..., None] + phase).mean(-2) * 2.5
        return img.clip(0, 1), s  # s is the z-depth (cam-frame ray z = 1)

    T = torch.from_numpy
    K_r = intrinsics_scale(T(K), K_scale).numpy()
    ref_img, _ = render(E_ref, K, W, H)
    _, depth = render(E_ref, K_r, round(W * K_scale), round(H * K_scale))
    srcs = [render(E, K, W, H)[0] for E in E_src]
    return dict(
        ref=T(ref_img).permute(2, 0, 1)[None].contiguous(),
        src=torch.stack([T(s).permute(2, 0, 1) for s in srcs])[None].contiguous(),
        depth=T(depth)[None].contiguous(),
        K=T(K)[None],
        E=T(E_ref)[None],
        Ks=T(K)[None, None].repeat(1, S, 1, 1),
        Es=torch.stack([T(E) for E in E_src])[None],
    )



def _inputs(v, depth, interval, valid=None):
    return RefinementInputs(v["ref"], v["src"], v["K"], v["E"], v["Ks"], v["Es"], depth, interval, valid)


def test_analytic_loop_equals_the_autograd_loop():
    v = _plane_views(W=24, H=20, S=2, seed=1)
    d = v["depth"] * 1.03
    cfg = RefinementConfig(iterations=5, band_rows=7)
    a = refine(_inputs(v, d, 0.04 * d), cfg)  # float32, banded
    b = refine(_inputs(v, d, 0.04 * d), cfg, gradient="autograd")  # float64, whole map
    moved = (b - d).abs().max().item()
    err = (a - b).abs().max().item()
    print(f"largest |analytic - autograd| after 5 steps: {err:.2e} (largest move {moved:.2e})")
    assert moved > 1e-3 and err <= 2e-3 * moved


def test_refinement_lowers_the_energy_and_respects_the_clamp():
    v = _plane_views(W=24, H=20, seed=8)
    step = 0.25  # relative plane step: ~1 px of motion in the sources at this size
    d = v["depth"] * (1 + 0.5 * step)
    interval = step * d
    cfg = RefinementConfig()
    inp = _inputs(v, d, interval)
    out = refine(inp, cfg)
    rho_step = interval / d**2
    assert ((1 / out - 1 / d).abs() <= cfg.max_offset * rho_step * (1 + 1e-6)).all()
    P = _prepare(inp, cfg, torch.float64)
    e0, e1 = refinement_energy(d, P, cfg).item(), refinement_energy(out, P, cfg).item()
    assert e1 < e0, (e0, e1)
    assert (out - v["depth"]).abs().mean() < 0.5 * (d - v["depth"]).abs().mean()


def _loss_weights(shape, seed=4):
    return torch.from_numpy(np.random.default_rng(seed).uniform(-1, 1, shape))


def test_create_graph_gradients_match_central_differences():
    v = _plane_views(W=20, H=16, seed=5)
    depth0 = v["depth"] * (1 + 0.3 * 0.05)  # 0.3 of a plane step off
    interval = 0.05 * v["depth"]
    cfg = RefinementConfig(iterations=2)
    w = _loss_weights(depth0.shape)

    def loss(d, ref):
        inp = RefinementInputs(ref, v["src"], v["K"], v["E"], v["Ks"], v["Es"], d, interval)
        return (refine(inp, cfg, gradient="autograd", create_graph=True) * w).sum()

    d = depth0.clone().requires_grad_(True)
    ref = v["ref"].clone().requires_grad_(True)
    g_d, g_ref = torch.autograd.grad(loss(d, ref), (d, ref))
    h = 1e-6
    y, x = 10, 13
    dp, dm = depth0.clone(), depth0.clone()
    dp[0, y, x] += h
    dm[0, y, x] -= h
    fd = (loss(dp, v["ref"]) - loss(dm, v["ref"])).item() / (2 * h)
    assert abs(fd - g_d[0, y, x].item()) <= 1e-4 * max(1.0, abs(fd))
    c, y, x = 2, 9, 11
    rp, rm = v["ref"].clone(), v["ref"].clone()
    rp[0, c, y, x] += h
    rm[0, c, y, x] -= h
    fd = (loss(depth0, rp) - loss(depth0, rm)).item() / (2 * h)
    assert abs(fd - g_ref[0, c, y, x].item()) <= 1e-4 * max(1.0, abs(fd))
    assert abs(fd) > 1e-6  # the image does steer the refined depth


def test_batch_of_two_equals_two_single_runs():
    a, b = _plane_views(seed=0), _plane_views(seed=7, baseline=0.7)
    da, db = a["depth"] * 1.012, b["depth"] * 0.99
    da[0, :3, :4] = 0.0  # a hole in one of them
    cfg = RefinementConfig(iterations=8)
    ia, ib = 0.04 * a["depth"], torch.tensor([0.15])
    singles = [refine(_inputs(a, da, ia), cfg), refine(_inputs(b, db, ib), cfg)]
    cat = {k: torch.cat([a[k], b[k]]) for k in ("ref", "src", "K", "E", "Ks", "Es")}
    both = refine(_inputs(cat, torch.cat([da, db]), torch.cat([ia, ib.expand_as(ia)])), cfg)
    assert torch.allclose(both, torch.cat(singles), atol=1e-5, rtol=1e-5)
    assert (both[0, :3, :4] == 0).all()
    assert not torch.allclose(both, torch.cat([da, db]))  # it did move


def test_upsampled_low_resolution_depth_refines_against_full_resolution_images():
    # depth at 1/2 of the image resolution, refined ×2 (the paper's Tanks and Temples setting), with the
    # photo term at full resolution (a grid finer than the depth's: the bilinear adjoint path)
    photo_scale = 1.0
    full = _plane_views(W=48, H=32, S=3, seed=2, baseline=0.6)
    low = _plane_views(W=48, H=32, S=3, seed=2, baseline=0.6, K_scale=0.5)["depth"]  # GT at the 1/2-res pixels
    step = 0.02  # relative plane step
    init = low * (1 + step * 0.45)  # almost half a plane off
    out = refine(_inputs(full, init, step * init), RefinementConfig(upsample=2, photo_scale=photo_scale))
    assert out.shape == full["depth"].shape
    up = F.interpolate(init[:, None], scale_factor=2, mode="bilinear", align_corners=False)[:, 0]
    inner = (slice(None), slice(3, -3), slice(3, -3))
    e0 = (up - full["depth"]).abs()[inner].mean()
    e1 = (out - full["depth"]).abs()[inner].mean()
    assert e1 < 0.5 * e0, (e0.item(), e1.item())


def test_edge_upsampling_keeps_the_two_sides_of_a_depth_jump():
    # a 6×8 map: a slanted plane (left) in front of a far plane (right), jump between columns 3 and 4
    xs = torch.arange(8, dtype=torch.float64)
    depth = torch.where(xs < 4, 2.0 + 0.01 * xs, 3.0).expand(1, 6, 8).clone()
    depth[0, 0, 0] = 0.0  # a hole stays out of the 3×3 ranges
    ok = depth > 0
    edges = _depth_edges(depth, ok, 0.05 * depth)
    assert edges[0, :, 3:5].all() and not edges[0, :, :3][ok[0, :, :3]].any() and not edges[0, :, 5:].any()
    up = _upsample_edges(depth, ok, (12, 16), edges)
    bil = _upsample_valid(depth, ok, (12, 16), "bilinear")
    near = F.interpolate(depth[:, None], size=(12, 16), mode="nearest")[:, 0]
    fine_edges = edges.repeat_interleave(2, 1).repeat_interleave(2, 2)
    assert torch.equal(up[fine_edges], near[fine_edges])  # no blend across the jump ...
    assert torch.equal(up[~fine_edges], bil[~fine_edges])  # ... bilinear over valid pixels elsewhere
    assert bool(((bil[0, 2:, 7:9] > 2.1) & (bil[0, 2:, 7:9] < 2.9)).any())  # bilinear blends the two sides
    assert bool(((up[0, 2:, 7:9] < 2.1) | (up[0, 2:, 7:9] > 2.9)).all())
    # the refinement's own start on the ×2 grid is that map
    v = _plane_views(W=32, H=24, S=2, seed=3)
    d = F.interpolate(v["depth"][:, None], size=(12, 16), mode="bilinear", antialias=True)[:, 0]
    d[..., 8:] *= 1.5
    P = _prepare(_inputs(v, d, 0.02 * d), RefinementConfig(upsample=2, upsample_mode="edge"), torch.float64)
    e = _depth_edges(d, d > 0, 0.05 * d)
    assert torch.allclose(P.D0, _upsample_edges(d, d > 0, (24, 32), e), rtol=1e-12, atol=0)


def test_discrete_jump_finds_a_start_one_plane_off():
    """A start one whole plane step off everywhere (a depth map at ¼ of the image size, the network's) jumps
    back to the GT's plane: the best of the shifts −1, 0, +1 plane; from the GT itself it stays."""
    v = _plane_views(W=96, H=64, S=3, seed=2, baseline=0.6)
    gt = _plane_views(W=96, H=64, S=3, seed=2, baseline=0.6, K_scale=0.25)["depth"]
    step = 0.03  # relative plane step: ~1 px of motion in the sources
    iv = step * gt
    rho_step = iv / gt**2  # one plane, in inverse depth
    off = 1 / (1 / gt + rho_step)  # one plane nearer
    cfg = RefinementConfig()
    for start, want in ((off, -1.0), (gt, 0.0)):
        P = _prepare(_inputs(v, start, step * start), cfg, torch.float32)
        photo = tuple(P.ref.shape[-2:])
        x = _jump_start(P, cfg, photo, _valid_up(P.ok, photo))
        planes = x * P.unit_rho / P.step_rho
        inner = planes[0, 2:-2, 2:-2]
        share = (inner - want).abs().lt(1e-3).float().mean().item()
        print(f"start {want:+.0f} plane: {share:.3f} of the inner pixels pick it")
        assert share >= 0.9


def test_result_scales_with_the_scene():
    v = _plane_views(W=24, H=20, seed=6)
    d = v["depth"] * 1.01
    cfg = RefinementConfig(iterations=8)
    out = refine(_inputs(v, d, 0.04 * d), cfg, gradient="autograd")
    s = 1000.0  # metres → millimetres
    Es, E = v["Es"].clone(), v["E"].clone()
    Es[..., :3, 3] *= s
    E[..., :3, 3] *= s
    inp = RefinementInputs(v["ref"], v["src"], v["K"], E, v["Ks"], Es, d * s, 0.04 * d * s)
    out_s = refine(inp, cfg, gradient="autograd")
    assert torch.allclose(out_s / s, out, rtol=1e-9, atol=0)
    assert (out - d).abs().max() > 1e-4 * d.mean()


def test_grey_photo_term_is_the_rgb_one_on_grey_images():
    """``photo_channels="grey"`` is the RGB photo term on the channels' mean: with three equal channels the
    pooled statistics are 3× one channel's, so RGB with ``zncc_eps`` 3ε equals grey with ε (float32 loops)."""
    v = _plane_views(W=32, H=24, S=2, seed=9)
    d = v["depth"] * 1.015
    eps = 5e-4
    grey = {**v, "ref": v["ref"].mean(1, keepdim=True).expand(-1, 3, -1, -1).contiguous(),
            "src": v["src"].mean(2, keepdim=True).expand(-1, -1, 3, -1, -1).contiguous()}
    a = refine(_inputs(v, d, 0.04 * d), RefinementConfig(iterations=6, photo_channels="grey", zncc_eps=eps))
    b = refine(_inputs(grey, d, 0.04 * d), RefinementConfig(iterations=6, photo_channels="rgb", zncc_eps=3 * eps))
    c = refine(_inputs(v, d, 0.04 * d), RefinementConfig(iterations=6, photo_channels="rgb", zncc_eps=3 * eps))
    moved = (a - d).abs().max().item()
    assert moved > 1e-3 * d.mean().item()
    assert (a - b).abs().max().item() <= 1e-3 * moved  # float32 rounding, not a different energy ...
    assert (a - c).abs().max().item() > 1e-2 * moved  # ... which the colours are


def test_bad_inputs_raise_input_error():
    v = _plane_views(W=16, H=12)
    with pytest.raises(InputError):
        refine(_inputs(v, v["depth"][0], 0.1))
    with pytest.raises(InputError):
        refine(_inputs(v, v["depth"], torch.tensor([0.1, 0.2, 0.3])))
    with pytest.raises(InputError):
        refine(_inputs(v, v["depth"], -0.1))
    with pytest.raises(InputError):
        refine(RefinementInputs(v["ref"], v["src"], v["K"], v["E"], v["Ks"][:, :1], v["Es"], v["depth"], 0.1))
    with pytest.raises(InputError):
        RefinementConfig(window=4)
    with pytest.raises(InputError):
        refine(_inputs(v, v["depth"], 0.1), gradient="magic")


# ----------------------------------------------------------------------------------------------
# From a plane-snapped GT on a generated scene


@pytest.fixture(scope="module")
def ring_scene(tmp_path_factory):
    from rmvsnet.data import Scene
    from rmvsnet.data.synthetic import generate_scene

    p = generate_scene(tmp_path_factory.mktemp("ring3"), seed=3, num_views=5, size=(160, 128), kind="ring",
                       gt_samples=3000, gt_points=1000)
    return Scene.from_folder(p)


def _reference_and_sources(scene):
    """View 0 and its sources ``scene.source_ids(0, 5)``: images (1, N, 3, H, W) in float32, K (1, N, 3, 3) and
    E (1, N, 4, 4) in float64, the reference's GT depth (1, H, W) in float64, and the loaded views."""
    views = [scene.load_view(i) for i in [0] + scene.source_ids(0, 5)]
    T = lambda a: torch.from_numpy(np.ascontiguousarray(a)).float()  # noqa: E731
    img = torch.stack([T(v.image).permute(2, 0, 1) for v in views])[None]
    K = torch.stack([T(v.K) for v in views])[None].double()
    E = torch.stack([T(v.E) for v in views])[None].double()
    return img, K, E, torch.from_numpy(views[0].depth).double()[None], views


def _snapped_start(depth, dmin, dmax, D):
    """``depth`` (1, H, W) snapped to the nearest of D inverse-depth planes on [dmin, dmax]: the start, its
    per-pixel plane interval and the mask of pixels with a plane (0 and 1 elsewhere)."""
    idx, ok = nearest_hypothesis_index(depth, dmin, dmax, D)
    init = depth_hypotheses(dmin, dmax, D).to(depth)[0][idx] * ok
    interval = torch.where(ok, init**2 * (1 / dmin - 1 / dmax) / (D - 1), torch.ones_like(init))
    return init, interval, ok


def _near_median_ratio(e0, e1, label=""):
    """Median of the after-errors ``e1`` over the median of the before-errors ``e0`` on the near pixels (initial
    error within 2 % of the range), printed; and the near mask."""
    near = e0 <= 0.02
    ratio = (e1[near].median() / e0[near].median()).item()
    print(f"{label}near-pixel median error {e0[near].median().item():.5f} -> {e1[near].median().item():.5f} "
          f"of the range ({ratio:.3f}x, {int(near.sum())} pixels)")
    return ratio, near


def test_error_falls_from_a_plane_snapped_gt(ring_scene):
    img, K, E, gt, views = _reference_and_sources(ring_scene)
    dmin, dmax = views[0].depth_min, views[0].depth_max
    init, interval, ok = _snapped_start(gt, dmin, dmax, 64)
    # jump_planes=0: a start on the image's own grid snapped to within ½ plane everywhere, where the discrete
    # jump has nothing to gain and its 5×5-window costs are noisy (0.893 with it, docs/RESULTS.md, issue #16)
    out = refine(RefinementInputs(img[:, 0], img[:, 1:], K[:, 0], E[:, 0], K[:, 1:], E[:, 1:], init.float(),
                                  interval.float(), ok), RefinementConfig(jump_planes=0)).double()
    assert out.shape == gt.shape and (out[~ok] == 0).all() and (out[ok] > 0).all()
    rng = dmax - dmin
    e0, e1 = (init - gt).abs()[ok] / rng, (out - gt).abs()[ok] / rng
    ratio, _ = _near_median_ratio(e0, e1)
    assert ratio < 0.5  # measured 0.468 (ring seed 3, 160×128, D = 64, defaults but jump_planes=0)


def test_error_falls_from_a_plane_snapped_half_resolution_start_at_x2(ring_scene):
    """The ×2 refinement with the defaults: a start snapped to D = 32 planes on a grid of half the image size,
    refined on the image grid against the full-resolution photos, gets closer to the GT than its bilinear
    upsampling (the ``rmvsnet reconstruct`` setting: ×2 of a coarser map)."""
    img, K, E, gt, views = _reference_and_sources(ring_scene)
    dmin, dmax = views[0].depth_min, views[0].depth_max
    ok_full = gt > 0
    low = F.avg_pool2d(gt[:, None], 2)[:, 0]
    low_ok = F.avg_pool2d(ok_full[:, None].double(), 2)[:, 0] > 0.999  # all four GT samples valid
    init, interval, ok = _snapped_start(torch.where(low_ok, low, torch.zeros_like(low)), dmin, dmax, 32)
    init, ok = init * low_ok, ok & low_ok
    cfg = RefinementConfig(upsample=2, jump_planes=0)  # as above: a snapped start (0.751 with the jump)
    out = refine(RefinementInputs(img[:, 0], img[:, 1:], K[:, 0], E[:, 0], K[:, 1:], E[:, 1:], init.float(),
                                  interval.float(), ok), cfg).double()
    assert out.shape == gt.shape
    start = _upsample_valid(init, ok, tuple(gt.shape[-2:]), "bilinear")
    both = ok_full & (out > 0) & (start > 0)
    rng = dmax - dmin
    e0, e1 = (start - gt).abs()[both] / rng, (out - gt).abs()[both] / rng
    ratio, near = _near_median_ratio(e0, e1, "x2: ")
    assert near.sum() > 0.5 * both.sum()
    assert ratio < 0.7  # measured 0.646 (ring seed 3, 160×128, D = 32, defaults but jump_planes=0)
