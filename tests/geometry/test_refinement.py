"""Energy terms of the variational refinement: the analytic gradients against autograd, autograd
against central differences (float64), the projection against the reprojection module, the photo
cost against a brute-force window loop, banding, and the smoothness against a loop."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from rmvsnet.errors import InputError
from rmvsnet.geometry.refinement import (
    _box_sum,
    _window_sum,
    photometric_cost,
    photometric_energy,
    photometric_energy_and_gradient,
    project_depth,
    projection_coefficients,
    smoothness_energy,
    smoothness_energy_and_gradient,
    smoothness_weights,
    source_gradients,
    view_weights,
)
from rmvsnet.geometry.reprojection import reproject_depth

# Kornia's central differences vs the exact derivative of the bilinear interpolation, relative L2 over the map
# (they differ at the replicated image border, where Kornia's is half the one-sided difference, and between
# pixel centres, where the exact one is piecewise constant)
KORNIA_REL_TOL = 0.25


def _rotation(rx: float, ry: float) -> torch.Tensor:
    cx, sx, cy, sy = np.cos(rx), np.sin(rx), np.cos(ry), np.sin(ry)
    Rx = np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
    Ry = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    return torch.from_numpy(Rx @ Ry)


def _views(H=20, W=24, S=2, seed=0):
    """Smooth random images (float64), a reference at the origin and S slightly moved sources, and a
    smooth depth map around 3."""
    g = torch.Generator().manual_seed(seed)
    img = torch.rand(1 + S, 3, H // 3 + 2, W // 3 + 2, generator=g, dtype=torch.float64)
    img = F.interpolate(img, size=(H, W), mode="bicubic", align_corners=False).clamp(0, 1)
    K = torch.tensor([[1.1 * W, 0, (W - 1) / 2], [0, 1.1 * W, (H - 1) / 2], [0, 0, 1]], dtype=torch.float64)
    E = torch.eye(4, dtype=torch.float64).repeat(1 + S, 1, 1)
    for i in range(1, S + 1):
        E[i, :3, :3] = _rotation(0.01 * i, -0.02 * i)
        E[i, :3, 3] = torch.tensor([-0.25 * i, 0.1, 0.02], dtype=torch.float64)
    yy, xx = torch.meshgrid(torch.arange(H, dtype=torch.float64), torch.arange(W, dtype=torch.float64), indexing="ij")
    depth = (3.0 + 0.3 * torch.sin(xx / 5) + 0.01 * yy)[None]
    return dict(ref=img[:1], src=img[1:][None], K=K[None], E=E[:1], Ks=K[None, None].repeat(1, S, 1, 1),
                Es=E[1:][None], depth=depth)


def _ab(v):
    H, W = v["depth"].shape[-2:]
    return projection_coefficients(v["K"], v["E"], v["Ks"], v["Es"], (H, W))


def test_projection_matches_reproject_depth():
    v = _views()
    A, b = _ab(v)
    u, vv, z, du, dv = project_depth(v["depth"], A, b)
    for i in range(v["Ks"].shape[1]):
        uv, zz = reproject_depth(v["depth"], v["K"], v["E"], v["Ks"][:, i], v["Es"][:, i])
        assert torch.allclose(u[:, i], uv[..., 0], atol=1e-9) and torch.allclose(vv[:, i], uv[..., 1], atol=1e-9)
        assert torch.allclose(z[:, i], zz, atol=1e-9)
        # derivatives against central differences of the independent projection
        h = 1e-6
        up, _ = reproject_depth(v["depth"] + h, v["K"], v["E"], v["Ks"][:, i], v["Es"][:, i])
        um, _ = reproject_depth(v["depth"] - h, v["K"], v["E"], v["Ks"][:, i], v["Es"][:, i])
        fd = (up - um) / (2 * h)
        assert torch.allclose(du[:, i], fd[..., 0], atol=1e-6) and torch.allclose(dv[:, i], fd[..., 1], atol=1e-6)


def test_photo_cost_matches_a_brute_force_window_loop():
    v = _views(H=10, W=12, S=1, seed=3)
    A, b = _ab(v)
    cost, mask = photometric_cost(v["depth"], v["ref"], v["src"], A, b, window=3, eps=0.05, min_fraction=0.5)
    u, vv, _, _, _ = project_depth(v["depth"], A, b)
    src = v["src"][0, 0].numpy()
    H, W = 10, 12

    def bilinear(x, y):
        x0, y0 = min(int(np.floor(x)), W - 2), min(int(np.floor(y)), H - 2)
        fx, fy = x - x0, y - y0
        return ((1 - fx) * (1 - fy) * src[:, y0, x0] + fx * (1 - fy) * src[:, y0, x0 + 1]
                + (1 - fx) * fy * src[:, y0 + 1, x0] + fx * fy * src[:, y0 + 1, x0 + 1])

    inside = lambda y, x: 0 <= u[0, 0, y, x] <= W - 1 and 0 <= vv[0, 0, y, x] <= H - 1  # noqa: E731
    ref = v["ref"][0].numpy()
    checked = 0
    for y in range(H):
        for x in range(W):
            win = [(q, p) for q in range(y - 1, y + 2) for p in range(x - 1, x + 2) if 0 <= q < H and 0 <= p < W]
            seen = [(q, p) for q, p in win if inside(q, p)]
            counts = inside(y, x) and len(seen) >= 0.5 * len(win)
            assert bool(mask[0, 0, y, x]) == counts
            if not counts:
                continue
            a = np.stack([ref[:, q, p] for q, p in seen], 1)  # (C, n)
            s = np.stack([bilinear(float(u[0, 0, q, p]), float(vv[0, 0, q, p])) for q, p in seen], 1)
            cov = ((a - a.mean(1, keepdims=True)) * (s - s.mean(1, keepdims=True))).mean(1).sum()
            va, vs = a.var(1).sum(), s.var(1).sum()
            want = 1 - cov / np.sqrt(va * vs + 0.05**2)
            assert cost[0, 0, y, x].item() == pytest.approx(want, abs=1e-10)
            checked += 1
    assert checked > H * W // 2


@pytest.mark.parametrize("seed,channels", [(0, 3), (1, 3), (2, 1)])  # RGB, and grey (photo_channels="grey")
def test_analytic_photo_gradient_equals_autograd(seed, channels):
    v = _views(seed=seed)
    if channels == 1:
        v["ref"], v["src"] = v["ref"].mean(1, keepdim=True), v["src"].mean(2, keepdim=True)
    A, b = _ab(v)
    d = v["depth"].clone().requires_grad_(True)
    e = photometric_energy(d, v["ref"], v["src"], A, b)
    (g,) = torch.autograd.grad(e.sum(), d)
    e2, g2 = photometric_energy_and_gradient(v["depth"], v["ref"], v["src"], A, b)
    assert e2.item() == pytest.approx(e.item(), rel=1e-12)
    err = (g - g2).abs().max().item()
    print(f"largest |analytic - autograd| = {err:.2e} (largest gradient {g.abs().max().item():.2e})")
    assert err <= 1e-10 * g.abs().max().item()
    assert g.abs().max() > 0.01  # not vacuous


def test_photo_gradient_matches_central_differences():
    v = _views(seed=2)
    A, b = _ab(v)
    _, g = photometric_energy_and_gradient(v["depth"], v["ref"], v["src"], A, b)
    h, checked = 1e-6, 0
    for y, x in [(5, 7), (12, 16), (15, 20), (9, 3), (3, 12)]:
        dp, dm = v["depth"].clone(), v["depth"].clone()
        dp[0, y, x] += h
        dm[0, y, x] -= h
        fd = (photometric_energy(dp, v["ref"], v["src"], A, b) - photometric_energy(dm, v["ref"], v["src"], A, b))
        fd = fd.item() / (2 * h)
        assert abs(fd - g[0, y, x].item()) <= 1e-5 * max(1.0, abs(fd)), (y, x, fd, g[0, y, x].item())
        checked += abs(fd) > 1e-3
    assert checked >= 3


def test_kornia_image_gradients_against_autograd():
    """Kornia's central-difference image gradients sampled bilinearly, in place of the exact derivative of the
    bilinear interpolation: on smooth images the analytic gradient stays within a stated tolerance of autograd's
    exact one (float64), and it is not the exact one (the two paths differ)."""
    v = _views(H=40, W=48, seed=0)
    g = torch.Generator().manual_seed(1)
    img = torch.rand(3, 3, 8, 10, generator=g, dtype=torch.float64)  # ~5 px per random sample: smooth
    img = F.interpolate(img, size=(40, 48), mode="bicubic", align_corners=False).clamp(0, 1)
    ref, src = img[:1], img[1:][None]
    A, b = _ab(v)
    d = v["depth"].clone().requires_grad_(True)
    (gr,) = torch.autograd.grad(photometric_energy(d, ref, src, A, b).sum(), d)
    e, gk = photometric_energy_and_gradient(v["depth"], ref, src, A, b, src_grads=source_gradients(src))
    assert e.item() == pytest.approx(photometric_energy(v["depth"], ref, src, A, b).item(), rel=1e-12)
    rel = ((gk - gr).norm() / gr.norm()).item()
    cos = F.cosine_similarity(gk.flatten(), gr.flatten(), dim=0).item()
    print(f"kornia vs autograd: relative L2 difference {rel:.3f}, cosine {cos:.4f}")  # measured 0.170, 0.9867
    assert rel < KORNIA_REL_TOL and cos > 0.98
    assert rel > 1e-3  # a different derivative, not the exact path by accident


@pytest.mark.parametrize("best", [1, 2])
def test_best_view_gradient_equals_autograd(best):
    v = _views(S=3, seed=5)
    A, b = _ab(v)
    d = v["depth"].clone().requires_grad_(True)
    e = photometric_energy(d, v["ref"], v["src"], A, b, best=best)
    (g,) = torch.autograd.grad(e.sum(), d)
    e2, g2 = photometric_energy_and_gradient(v["depth"], v["ref"], v["src"], A, b, best=best)
    assert e2.item() == pytest.approx(e.item(), rel=1e-12)
    assert (g - g2).abs().max().item() <= 1e-10 * g.abs().max().item()
    # the selection: at each pixel the mean of the `best` lowest per-view costs, by a sort
    cost, counts = photometric_cost(v["depth"], v["ref"], v["src"], A, b)
    c = torch.where(counts, cost, torch.full_like(cost, float("inf"))).sort(dim=1).values[:, :best]
    want = torch.where(torch.isfinite(c), c, torch.zeros_like(c)).sum() / best
    assert e.item() == pytest.approx(want.item(), rel=1e-12)
    assert e.item() < photometric_energy(v["depth"], v["ref"], v["src"], A, b).item()  # the worst views left out
    torch.testing.assert_close(view_weights(cost, counts, None), counts.double() / 3, rtol=1e-12, atol=1e-15)


def test_box_sums_against_kornia_and_a_loop():
    """The analytic gradient's box sums (shifted adds) against the reference energy's (Kornia's box filter)
    and a brute-force loop, zero outside the map, float64; windows wider than the map too."""
    g = torch.Generator().manual_seed(6)
    x = torch.rand(2, 3, 7, 9, generator=g, dtype=torch.float64)
    for window in (1, 3, 5, 9, 17):
        r = window // 2
        loop = torch.zeros_like(x)
        for y in range(7):
            for xx in range(9):
                loop[..., y, xx] = x[..., max(0, y - r):y + r + 1, max(0, xx - r):xx + r + 1].sum((-2, -1))
        torch.testing.assert_close(_box_sum(x, window), loop, rtol=1e-12, atol=1e-12)
        for rows in ((0, 7), (2, 5), (0, 1), (6, 7)):  # only some output rows
            torch.testing.assert_close(_box_sum(x, window, rows), loop[..., rows[0]:rows[1], :], rtol=1e-12, atol=1e-12)
        torch.testing.assert_close(_window_sum(x, window), loop, rtol=1e-12, atol=1e-12)


def test_bands_give_the_whole_map():
    v = _views(H=23, W=16, seed=4)
    A, b = _ab(v)
    e, g = photometric_energy_and_gradient(v["depth"], v["ref"], v["src"], A, b, window=5)
    total, H, ctx = 0.0, 23, 4
    for r0 in range(0, H, 7):
        r1 = min(H, r0 + 7)
        a0, a1 = max(0, r0 - ctx), min(H, r1 + ctx)
        eb, gb = photometric_energy_and_gradient(v["depth"][:, a0:a1], v["ref"][..., a0:a1, :], v["src"],
                                                 A[..., a0:a1, :], b, window=5, rows=(r0 - a0, r1 - a0),
                                                 edges=(a0 == 0, a1 == H))
        assert torch.allclose(gb, g[:, r0:r1], atol=1e-12, rtol=0)
        total += eb.item()
    assert total == pytest.approx(e.item(), rel=1e-12)


def test_per_pixel_energy_is_the_reference_cost_and_sums_to_the_energy():
    v = _views(H=23, W=16, seed=5)
    A, b = _ab(v)
    e, _ = photometric_energy_and_gradient(v["depth"], v["ref"], v["src"], A, b)
    ep, none = photometric_energy_and_gradient(v["depth"], v["ref"], v["src"], A, b, per_pixel=True,
                                               with_gradient=False)
    cost, counts = photometric_cost(v["depth"], v["ref"], v["src"], A, b)  # the autograd reference, float64
    want = (view_weights(cost, counts) * cost).sum(1)
    assert none is None and ep.shape == v["depth"].shape
    assert torch.allclose(ep, want, atol=1e-12, rtol=0)
    assert ep.sum().item() == pytest.approx(e.item(), rel=1e-12) and ep.abs().max() > 0.01


@pytest.mark.parametrize("delta", [None, 0.5])  # quadratic, Charbonnier
def test_smoothness_against_a_loop_and_autograd(delta):
    rng = np.random.default_rng(2)
    depth = torch.from_numpy(rng.uniform(1, 2, (1, 5, 6)))
    depth[0, 2, 3] = 0.0  # a hole: its pairs drop out
    img = torch.from_numpy(rng.uniform(0, 1, (1, 3, 5, 6)))
    unit = torch.from_numpy(rng.uniform(0.05, 0.1, (1, 5, 6)))
    weights = smoothness_weights(img, 10.0, 64.0, initial_depth=depth, max_jump=0.6)
    grey = img[0].mean(0) * 64.0
    want = 0.0
    for y in range(5):
        for x in range(6):
            for dy, dx in [(0, 1), (1, 0), (0, -1), (-1, 0)]:
                q = (y + dy, x + dx)
                if not (0 <= q[0] < 5 and 0 <= q[1] < 6) or depth[0, y, x] == 0 or depth[0, q[0], q[1]] == 0:
                    continue
                if abs(depth[0, y, x] - depth[0, q[0], q[1]]) > 0.6:  # a depth edge: the pair is left out
                    continue
                w = torch.exp(-((grey[y, x] - grey[q]) ** 2) / 10.0)
                u = max(unit[0, y, x], unit[0, q[0], q[1]])
                t2 = (((depth[0, y, x] - depth[0, q[0], q[1]]) / u) ** 2).item()
                rho = t2 if delta is None else 2 * delta**2 * (np.sqrt(1 + t2 / delta**2) - 1)
                want += (w * rho / 4).item()
    assert smoothness_energy(depth, weights, unit, delta=delta).item() == pytest.approx(want, rel=1e-10)
    d = depth.clone().requires_grad_(True)
    (g,) = torch.autograd.grad(smoothness_energy(d, weights, unit, delta=delta).sum(), d)
    e2, g2 = smoothness_energy_and_gradient(depth, weights, unit, delta=delta)
    assert e2.item() == pytest.approx(want, rel=1e-10)
    assert torch.allclose(g, g2, atol=1e-10 * float(g.abs().max()), rtol=0)
    if delta is not None:  # central differences of the robust energy, float64
        h = 1e-6
        for y, x in [(1, 1), (3, 4), (0, 5)]:
            dp, dm = depth.clone(), depth.clone()
            dp[0, y, x] += h
            dm[0, y, x] -= h
            fd = (smoothness_energy(dp, weights, unit, delta=delta) - smoothness_energy(dm, weights, unit, delta=delta))
            assert g2[0, y, x].item() == pytest.approx(fd.item() / (2 * h), rel=1e-5, abs=1e-6)


def test_shape_errors_are_input_errors():
    v = _views()
    A, b = _ab(v)
    with pytest.raises(InputError):
        photometric_energy(v["depth"][0], v["ref"], v["src"], A, b)
    with pytest.raises(InputError):
        photometric_energy(v["depth"][..., :-1], v["ref"], v["src"], A, b)
    with pytest.raises(InputError):
        projection_coefficients(v["K"], v["E"], v["Ks"][0], v["Es"], (4, 4))
