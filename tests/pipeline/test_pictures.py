"""Colour maps and the z-buffer point renderer."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from rmvsnet.data.io import read_image
from rmvsnet.pipeline.pictures import (
    VIRIDIS,
    colorize_depth,
    colorize_probability,
    render_point_cloud,
    save_png,
)


def luminance(rgb: np.ndarray) -> np.ndarray:
    return rgb.astype(np.float64) @ np.array([0.2126, 0.7152, 0.0722])


def test_lut_is_viridis_and_monotonic():
    assert VIRIDIS.shape == (256, 3) and VIRIDIS.dtype == np.uint8
    lum = luminance(VIRIDIS)
    assert np.all(np.diff(lum) > -0.72)  # lightness never decreases beyond one uint8 rounding step
    assert np.all(np.diff(lum[::4]) > 0)
    mpl = pytest.importorskip("matplotlib")
    ref = (mpl.colormaps["viridis"](np.linspace(0, 1, 256))[:, :3] * 255).round()
    assert np.abs(VIRIDIS.astype(np.float64) - ref).max() <= 3


def test_colorize_depth_order_black_holes_and_range():
    d = np.array([[0.0, 1.0, 2.0, 3.0, np.nan, 4.0]])
    img = colorize_depth(d)
    assert img.shape == (1, 6, 3) and img.dtype == np.uint8
    assert (img[0, 0] == 0).all() and (img[0, 4] == 0).all()
    lum = luminance(img[0, [1, 2, 3, 5]])
    assert np.all(np.diff(lum) > 0)  # nearer = darker, farther = lighter
    assert img[0, 1].tolist() == VIRIDIS[0].tolist() and img[0, 5].tolist() == VIRIDIS[255].tolist()
    fixed = colorize_depth(torch.tensor(d), dmin=0.0, dmax=8.0)  # tensors too; clipped to the range
    assert fixed[0, 5].tolist() == VIRIDIS[128].tolist()
    assert (colorize_depth(np.zeros((2, 3))) == 0).all()


def test_colorize_probability():
    p = np.linspace(0, 1, 11)[None]
    img = colorize_probability(p)
    assert img.shape == (1, 11, 3) and np.all(np.diff(luminance(img[0])) > 0)
    assert (colorize_probability(np.array([[np.inf]])) == 0).all()


K = np.array([[10.0, 0, 4.5], [0, 10.0, 3.5], [0, 0, 1]])


def test_zbuffer_keeps_nearest_in_any_order():
    near, far = [0.0, 0.0, 2.0], [0.0, 0.0, 5.0]  # both on the ray through the principal point
    red, green = [1.0, 0, 0], [0, 1.0, 0]
    for pts, cols in (([near, far], [red, green]), ([far, near], [green, red])):
        img = render_point_cloud(np.array(pts), np.array(cols), K, np.eye(4), 10, 8)
        assert img.shape == (8, 10, 3) and img.dtype == np.uint8
        assert img[4, 4].tolist() == [255, 0, 0]  # round(4.5) = 4 (half to even), row 3.5 → 4
        assert int((img.sum(-1) > 0).sum()) == 1


def test_render_matches_brute_force_and_point_size():
    rng = np.random.default_rng(0)
    pts = np.concatenate([rng.uniform(-1, 1, (400, 2)), rng.uniform(1, 6, (400, 1))], 1)
    pts[:10, 2] = -1.0  # behind the camera: never drawn
    cols = rng.integers(1, 256, (400, 3)).astype(np.uint8)
    E = np.eye(4)
    E[:3, 3] = [0.1, -0.2, 0.5]
    W, H = 10, 8
    img = render_point_cloud(torch.from_numpy(pts), cols, K, E, W, H)
    want = np.zeros((H, W, 3), np.uint8)
    zbest = np.full((H, W), np.inf)
    for p, c in zip(pts, cols, strict=True):
        cam = p + E[:3, 3]
        if cam[2] <= 0:
            continue
        u, v = np.round(K[0, 0] * cam[0] / cam[2] + K[0, 2]), np.round(K[1, 1] * cam[1] / cam[2] + K[1, 2])
        if 0 <= u < W and 0 <= v < H and cam[2] < zbest[int(v), int(u)]:
            zbest[int(v), int(u)] = cam[2]
            want[int(v), int(u)] = c
    assert np.array_equal(img, want)
    big = render_point_cloud(np.array([[0.0, 0, 2]]), np.array([[1.0, 1, 1]]), K, np.eye(4), 10, 8, point_size=3)
    assert int((big.sum(-1) > 0).sum()) == 9 and big[3:6, 3:6].min() == 255


def test_save_png_roundtrip(tmp_path):
    img = np.random.default_rng(1).integers(0, 256, (5, 7, 3)).astype(np.uint8)
    save_png(tmp_path / "a" / "x.png", img)
    back = read_image(tmp_path / "a" / "x.png")
    assert np.array_equal((back * 255).round().astype(np.uint8), img)
    assert [p.name for p in (tmp_path / "a").iterdir()] == ["x.png"]
