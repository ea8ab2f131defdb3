"""Variational depth refinement: autograd gradients against central differences (float64), error
reduction from a WTA staircase on generated scenes with exact GT, end-to-end differentiability,
batching, resolution handling and scale invariance."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from conftest import look_at

from rmvsnet.data import Scene
from rmvsnet.errors import InputError
from rmvsnet.geometry import depth_hypotheses, intrinsics_scale, nearest_hypothesis_index
from rmvsnet.geometry.photometric import window_mean, zncc
from rmvsnet.geometry.refinement import (
    RefinementConfig,
    _masked_zncc,
    photometric_cost,
    photometric_energy,
    refine_depth,
    refinement_energy,
    smoothness_energy,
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


def _args(v):
    return v["ref"], v["src"], v["K"], v["E"], v["Ks"], v["Es"]


# ----------------------------------------------------------------------------------------------
# Gradients


def test_photo_gradient_matches_central_differences():
    v = _plane_views()
    rng = np.random.default_rng(1)
    depth = v["depth"] * torch.from_numpy(1 + 0.01 * rng.standard_normal(v["depth"].shape))
    d = depth.clone().requires_grad_(True)
    e = photometric_energy(d, *_args(v))
    (g,) = torch.autograd.grad(e.sum(), d)
    h = 1e-6
    checked = 0
    for y, x in [(5, 7), (12, 16), (18, 25), (9, 3), (20, 12), (3, 28)]:
        dp, dm = depth.clone(), depth.clone()
        dp[0, y, x] += h
        dm[0, y, x] -= h
        fd = (photometric_energy(dp, *_args(v)) - photometric_energy(dm, *_args(v))).item() / (2 * h)
        assert abs(fd - g[0, y, x].item()) <= 1e-5 * max(1.0, abs(fd)), (y, x, fd, g[0, y, x].item())
        checked += abs(fd) > 1e-3  # the check is not vacuous
    assert checked >= 4


def test_total_energy_gradient_matches_central_differences():
    v = _plane_views(seed=3)
    depth = v["depth"] * 1.01
    unit = torch.full_like(depth, 0.02)
    cfg = RefinementConfig(smoothness=0.5, intensity_scale=25.5)  # make the smoothness term count
    d = depth.clone().requires_grad_(True)
    (g,) = torch.autograd.grad(refinement_energy(d, *_args(v), unit, config=cfg).sum(), d)
    for y, x in [(6, 9), (15, 20)]:
        dp, dm = depth.clone(), depth.clone()
        dp[0, y, x] += 1e-6
        dm[0, y, x] -= 1e-6
        fd = (refinement_energy(dp, *_args(v), unit, config=cfg) - refinement_energy(dm, *_args(v), unit, config=cfg))
        fd = fd.item() / 2e-6
        assert abs(fd - g[0, y, x].item()) <= 1e-5 * max(1.0, abs(fd))


def test_fused_masked_zncc_equals_the_geometry_zncc():
    rng = np.random.default_rng(3)
    a = torch.from_numpy(rng.uniform(0, 1, (2, 3, 12, 14)))
    b = 0.7 * a + 0.3 * torch.from_numpy(rng.uniform(0, 1, a.shape))
    w = torch.from_numpy(rng.uniform(0, 1, (2, 1, 12, 14)) > 0.3).double()
    corr, frac = _masked_zncc(a, b, w, 5, 3e-2)
    assert torch.allclose(corr, zncc(a, b, window=5, mask=w, eps=3e-2), atol=1e-12)
    assert torch.allclose(frac, window_mean(w, 5)[:, 0], atol=1e-12)


def test_smoothness_energy_against_a_loop():
    rng = np.random.default_rng(2)
    depth = torch.from_numpy(rng.uniform(1, 2, (1, 5, 6)))
    depth[0, 2, 3] = 0.0  # a hole: its pairs drop out
    img = torch.from_numpy(rng.uniform(0, 1, (1, 3, 5, 6)))
    unit = torch.from_numpy(rng.uniform(0.05, 0.1, (1, 5, 6)))
    grey = img[0].mean(0) * RefinementConfig.intensity_scale
    for nb, offs in [(4, [(0, 1), (1, 0), (0, -1), (-1, 0)]), (8, [(a, b) for a in (-1, 0, 1) for b in (-1, 0, 1)])]:
        want = 0.0
        for y in range(5):
            for x in range(6):
                for dy, dx in offs:
                    q = (y + dy, x + dx)
                    if (dy, dx) == (0, 0) or not (0 <= q[0] < 5 and 0 <= q[1] < 6):
                        continue
                    if depth[0, y, x] == 0 or depth[0, q[0], q[1]] == 0:
                        continue
                    w = torch.exp(-((grey[y, x] - grey[q]) ** 2) / 10.0)
                    u = max(unit[0, y, x], unit[0, q[0], q[1]])
                    want += (w * ((depth[0, y, x] - depth[0, q[0], q[1]]) / u) ** 2 / nb).item()
        got = smoothness_energy(depth, img, unit, neighbourhood=nb).item()
        assert got == pytest.approx(want, rel=1e-10)


# ----------------------------------------------------------------------------------------------
# Refinement from a WTA staircase on generated scenes

_SCENES = [("ring", 0), ("ring", 1), ("ring", 2), ("walk", 0), ("walk", 1)]
_NUM_DEPTH = 16  # at 128×96 one plane step moves the best source's projection by ~1–2 px (ring)
_LABEL_NOISE = 0.3  # fraction of pixels whose WTA label is off by ±1 plane


@pytest.fixture(scope="module")
def scenes(tmp_path_factory):
    from rmvsnet.data.synthetic import generate_scene

    out = []
    for kind, seed in _SCENES:
        p = generate_scene(tmp_path_factory.mktemp(f"{kind}{seed}"), seed=seed, num_views=5, size=(128, 96), kind=kind,
                           gt_samples=3000, gt_points=1000)
        out.append((f"{kind}{seed}", Scene.from_folder(p)))
    return out


def _staircase(view, seed, num_depth=_NUM_DEPTH, noise=_LABEL_NOISE, overshoot=True):
    """WTA-like initial depth: GT snapped to the nearest of ``num_depth`` inverse-depth planes, plus
    ±1-plane label noise on a fraction ``noise`` of the pixels. With ``overshoot`` the planes span
    [0.9·d_min, 1.25·d_max] of the cam file, so no plane sits on a surface (the generator's range ends
    2 % behind the farthest GT depth, which puts a walk scene's far wall almost exactly on the last
    plane). Returns GT, initial depth, depth interval (one plane step at each pixel) and validity."""
    gt = torch.from_numpy(view.depth).double()[None]
    dmin, dmax = view.depth_min, view.depth_max
    if overshoot:
        dmin, dmax = 0.9 * dmin, 1.25 * dmax
    idx, ok = nearest_hypothesis_index(gt, dmin, dmax, num_depth)
    g = torch.Generator().manual_seed(seed)
    flip = torch.randint(-1, 2, idx.shape, generator=g) * (torch.rand(idx.shape, generator=g) < noise)
    idx = (idx + flip).clamp(0, num_depth - 1)
    init = depth_hypotheses(dmin, dmax, num_depth).to(gt)[0][idx] * ok
    interval = torch.where(ok, init**2 * (1 / dmin - 1 / dmax) / (num_depth - 1), torch.ones_like(init))
    return gt, init, interval, ok


def _smooth_surfaces(gt, ok, jump=0.05, margin=3):
    """Valid pixels at least ``margin`` px from a depth jump of more than ``jump`` (relative)."""
    edge = torch.zeros_like(ok)
    edge[:, :, 1:] |= (gt[:, :, 1:] - gt[:, :, :-1]).abs() > jump * gt[:, :, 1:]
    edge[:, 1:] |= (gt[:, 1:] - gt[:, :-1]).abs() > jump * gt[:, 1:]
    return ok & ~(F.max_pool2d(edge[:, None].float(), 2 * margin + 1, 1, margin)[:, 0] > 0)


def _load(scene, num_sources=4):
    ids = [0] + scene.source_ids(0, num_sources)
    views = [scene.load_view(i) for i in ids]
    T = lambda a: torch.from_numpy(np.ascontiguousarray(a)).float()  # noqa: E731
    img = torch.stack([T(v.image).permute(2, 0, 1) for v in views])[None]
    K = torch.stack([T(v.K) for v in views])[None]
    E = torch.stack([T(v.E) for v in views])[None]
    src_depths = torch.stack([T(v.depth) for v in views[1:]])[None]
    return views[0], img, K, E, src_depths


def _refine_scene(scene, k, **staircase):
    view, img, K, E, src_depths = _load(scene)
    gt, init, interval, ok = _staircase(view, seed=k, **staircase)
    out = refine_depth(init.float(), img[:, 0], img[:, 1:], K[:, 0], E[:, 0], K[:, 1:], E[:, 1:],
                       interval.float(), src_depths=src_depths).double()
    assert out.shape == gt.shape and (out[~ok] == 0).all() and (out[ok] > 0).all()
    return gt, init, out, interval, ok


def test_refinement_reduces_error_from_a_wta_staircase(scenes):
    # a WTA-like start: planes not aligned with any surface, 30 % of the labels off by ±1 plane
    reductions, lines = [], []
    for k, (name, scene) in enumerate(scenes):
        gt, init, out, interval, ok = _refine_scene(scene, k)
        e0, e1 = (init - gt).abs()[ok].mean().item(), (out - gt).abs()[ok].mean().item()
        reductions.append(1 - e1 / e0)
        med = ((out - gt).abs() / interval)[_smooth_surfaces(gt, ok)].median().item()
        lines.append(f"{name}: MAE {e0:.4f} -> {e1:.4f} ({100 * reductions[-1]:.0f}%), smooth median {med:.3f} planes")
        assert e1 < e0, lines[-1]  # rises on no scene
        assert med < 0.25, lines[-1]
    print("\n" + "\n".join(lines) + f"\nmean {100 * np.mean(reductions):.1f}%")
    assert np.mean(reductions) >= 0.42, lines  # measured 47.4 % (ring 55-60 %, walk 29-34 %)


def test_pure_staircase_error_falls_on_every_scene(scenes):
    # GT snapped to planes over the cam file's own range, no label noise (issue #4: the depth MAE falls
    # by >= 30 % on average and rises on no scene). A walk scene's far wall sits on the last, widest
    # plane (staircase error there ~0.1-0.2 of a huge interval), so a small inverse-depth wobble there
    # is a large depth error: depth MAE must fall too, not only the error in plane steps. Measured at
    # the defaults: ring0 44 %, ring1 42 %, ring2 37 %, walk0 21 %, walk1 20 %, mean 32.9 %
    # (ring 5-6 / walk 5-6 with seeds 5-8: 54, 43, 24, 17 %, mean 34.5 %)
    lines, reductions = [], []
    for k, (name, scene) in enumerate(scenes):
        gt, init, out, interval, ok = _refine_scene(scene, k, noise=0.0, overshoot=False)
        step_rho = interval / init.clamp_min(1e-12) ** 2
        s0 = ((1 / init - 1 / gt).abs() / step_rho)[ok].mean().item()
        s1 = ((1 / out - 1 / gt).abs() / step_rho)[ok].mean().item()
        med = ((out - gt).abs() / interval)[_smooth_surfaces(gt, ok)].median().item()
        e0, e1 = (init - gt).abs()[ok].mean().item(), (out - gt).abs()[ok].mean().item()
        reductions.append(1 - e1 / e0)
        lines.append(f"{name}: depth MAE {e0:.4f} -> {e1:.4f} ({100 * reductions[-1]:.0f}%), "
                     f"plane-step MAE {s0:.3f} -> {s1:.3f}, smooth median {med:.3f}")
        assert e1 < 0.85 * e0, lines[-1]  # measured >= 20 % on every scene
        assert s1 < 0.9 * s0, lines[-1]
        assert med < 0.15, lines[-1]  # measured <= 0.10
    print("\n" + "\n".join(lines) + f"\nmean {100 * np.mean(reductions):.1f}%")
    assert np.mean(reductions) >= 0.30, lines  # measured 32.9 %


# ----------------------------------------------------------------------------------------------
# Differentiable end to end, batching, resolution, scale


def _loss_weights(shape, seed=4):
    return torch.from_numpy(np.random.default_rng(seed).uniform(-1, 1, shape))


def test_create_graph_gradients_match_central_differences():
    v = _plane_views(W=20, H=16, seed=5)
    depth0 = v["depth"] * (1 + 0.3 * 0.05)  # 0.3 of a plane step off
    interval = 0.05 * v["depth"]
    cfg = RefinementConfig(iterations=4)
    w = _loss_weights(depth0.shape)

    def loss(d, ref):
        return (refine_depth(d, ref, v["src"], v["K"], v["E"], v["Ks"], v["Es"], interval, config=cfg,
                             create_graph=True) * w).sum()

    d = depth0.clone().requires_grad_(True)
    ref = v["ref"].clone().requires_grad_(True)
    g_d, g_ref = torch.autograd.grad(loss(d, ref), (d, ref))
    assert g_d.abs().sum() > 0 and g_ref.abs().sum() > 0
    h = 1e-6
    for y, x in [(10, 13)]:
        dp, dm = depth0.clone(), depth0.clone()
        dp[0, y, x] += h
        dm[0, y, x] -= h
        fd = (loss(dp, v["ref"]) - loss(dm, v["ref"])).item() / (2 * h)
        assert abs(fd - g_d[0, y, x].item()) <= 1e-4 * max(1.0, abs(fd))
    for c, y, x in [(2, 9, 11)]:
        rp, rm = v["ref"].clone(), v["ref"].clone()
        rp[0, c, y, x] += h
        rm[0, c, y, x] -= h
        fd = (loss(depth0, rp) - loss(depth0, rm)).item() / (2 * h)
        assert abs(fd - g_ref[0, c, y, x].item()) <= 1e-4 * max(1.0, abs(fd))
        assert abs(fd) > 1e-6  # the image does steer the refined depth


def test_without_create_graph_the_steps_are_constants():
    v = _plane_views(W=20, H=16)
    d = (v["depth"] * 1.01).requires_grad_(True)
    out = refine_depth(d, *_args(v), 0.05 * v["depth"], config=RefinementConfig(iterations=3))
    (g,) = torch.autograd.grad(out.sum(), d)
    assert torch.equal(g, torch.ones_like(g))


def test_batch_of_two_equals_two_single_runs():
    a, b = _plane_views(seed=0), _plane_views(seed=7, baseline=0.7)
    da, db = a["depth"] * 1.012, b["depth"] * 0.99
    da[0, :3, :4] = 0.0  # a hole in one of them
    cfg = RefinementConfig(iterations=8)
    ia, ib = 0.04 * a["depth"], torch.tensor([0.15])
    singles = [refine_depth(da, *_args(a), ia, config=cfg), refine_depth(db, *_args(b), ib, config=cfg)]
    cat = {k: torch.cat([a[k], b[k]]) for k in ("ref", "src", "K", "E", "Ks", "Es")}
    both = refine_depth(torch.cat([da, db]), *_args(cat), torch.cat([ia, ib.expand_as(ia)]), config=cfg)
    assert torch.allclose(both, torch.cat(singles), atol=1e-12, rtol=0)
    assert (both[0, :3, :4] == 0).all()
    assert not torch.allclose(both, torch.cat([da, db]))  # it did move


def test_upsampled_low_resolution_depth_refines_against_full_resolution_images():
    # depth at 1/2 of the image resolution, refined at full resolution (paper's Tanks and Temples setting)
    full = _plane_views(W=48, H=32, S=3, seed=2, baseline=0.6)
    low = _plane_views(W=48, H=32, S=3, seed=2, baseline=0.6, K_scale=0.5)["depth"]  # GT at the 1/2-res pixels
    step = 0.02  # relative plane step
    init = low * (1 + step * 0.45)  # almost half a plane off
    interval = step * init
    out = refine_depth(init, *_args(full), interval, config=RefinementConfig(upsample=2))
    assert out.shape == full["depth"].shape
    up = F.interpolate(init[:, None], scale_factor=2, mode="bilinear", align_corners=False)[:, 0]
    inner = (slice(None), slice(3, -3), slice(3, -3))
    e0 = (up - full["depth"]).abs()[inner].mean()
    e1 = (out - full["depth"]).abs()[inner].mean()
    assert e1 < 0.5 * e0, (e0.item(), e1.item())


def test_result_scales_with_the_scene():
    v = _plane_views(W=24, H=20, seed=6)
    d = v["depth"] * 1.01
    cfg = RefinementConfig(iterations=8)
    out = refine_depth(d, *_args(v), 0.04 * d, config=cfg)
    s = 1000.0  # metres → millimetres
    Es, E = v["Es"].clone(), v["E"].clone()
    Es[..., :3, 3] *= s
    E[..., :3, 3] *= s
    out_s = refine_depth(d * s, v["ref"], v["src"], v["K"], E, v["Ks"], Es, 0.04 * d * s, config=cfg)
    assert torch.allclose(out_s / s, out, rtol=1e-9, atol=0)
    assert (out - d).abs().max() > 1e-4 * d.mean()


def test_refinement_lowers_the_energy_and_respects_the_clamp():
    v = _plane_views(W=24, H=20, seed=8)
    step = 0.25  # relative plane step: ~1 px of motion in the sources at this size
    d = v["depth"] * (1 + 0.5 * step)
    interval = step * d
    cfg = RefinementConfig()
    out = refine_depth(d, *_args(v), interval, config=cfg)
    rho_step = interval / d**2
    assert ((1 / out - 1 / d).abs() <= cfg.max_offset * rho_step * (1 + 1e-9)).all()
    e0 = refinement_energy(d, *_args(v), interval, config=cfg)
    e1 = refinement_energy(out, *_args(v), interval, config=cfg)
    assert e1 < e0
    assert (out - v["depth"]).abs().mean() < 0.5 * (d - v["depth"]).abs().mean()


def test_occlusion_masking_with_source_depths():
    v = _plane_views(seed=9)
    d = v["depth"]
    _, seen = photometric_cost(d, *_args(v))
    # a source depth map that puts a wall in front of everything: all occluded
    wall = torch.full(v["src"][:, :, 0].shape, 1.0, dtype=d.dtype)
    _, hidden = photometric_cost(d, *_args(v), src_depths=wall, occlusion_margin=0.1)
    assert seen.float().mean() > 0.5 and not hidden.any()
    # the true surface seen from the source (far behind) hides nothing
    far = torch.full_like(wall, 100.0)
    _, same = photometric_cost(d, *_args(v), src_depths=far)
    assert torch.equal(same, seen)


def test_bad_inputs_raise_input_error():
    v = _plane_views(W=16, H=12)
    with pytest.raises(InputError):
        refine_depth(v["depth"][0], *_args(v), 0.1)
    with pytest.raises(InputError):
        refine_depth(v["depth"], *_args(v), torch.tensor([0.1, 0.2, 0.3]))
    with pytest.raises(InputError):
        refine_depth(v["depth"], *_args(v), -0.1)
    with pytest.raises(InputError):
        RefinementConfig(neighbourhood=6)
    with pytest.raises(InputError):
        refine_depth(v["depth"], v["ref"], v["src"], v["K"], v["E"], v["Ks"][:, :1], v["Es"], 0.1)
