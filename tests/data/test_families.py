"""Scene families (objects, walk, wide, lowtex, repeat), their training draw, and the scoring functions of
benchmarks/quality.py, against independent computations (brute-force ray/plane intersections, an
analytic sphere, hand-computed scores)."""

from __future__ import annotations

import hashlib
import importlib.util
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from rmvsnet.data import read_image, read_pfm
from rmvsnet.data.synthetic import (
    DEFAULTS,
    FAMILIES,
    TRAINING_FAMILIES,
    build_scene,
    generate_scene,
    make_cameras,
    pinhole_rays,
    render_view,
    training_scene_options,
)

REPO = Path(__file__).resolve().parents[2]
TINY = {"num_views": 2, "size": (64, 48), "gt_points": 1000, "gt_samples": 20_000, "supersample": 1}


SUBPROCESS = ("objects", "wide")  # the families with the most photo-like materials; the texture code is shared


def _digest(path: Path) -> str:
    h = hashlib.sha256()
    for p in sorted(path.rglob("*")):
        if p.is_file():
            h.update(p.relative_to(path).as_posix().encode())
            h.update(p.read_bytes())
    return h.hexdigest()


@pytest.fixture(scope="module")
def family_digests(tmp_path_factory):
    root = tmp_path_factory.mktemp("fam")
    return {k: _digest(generate_scene(root / k, seed=11, kind=k, **TINY)) for k in FAMILIES}


def test_families_deterministic_in_process(family_digests, tmp_path):
    for k in FAMILIES:
        assert _digest(generate_scene(tmp_path / k, seed=11, kind=k, **TINY)) == family_digests[k], k
    other = _digest(generate_scene(tmp_path / "other", seed=12, kind="objects", **TINY))
    assert other != family_digests["objects"]


def test_families_identical_without_scikit_image(family_digests, tmp_path):
    """Textures depend on no optional package: a fresh process with scikit-image hidden writes the same bytes."""
    code = f"""
import sys, json, hashlib
sys.modules["skimage"] = None  # import skimage now fails
from pathlib import Path
from rmvsnet.data.synthetic import generate_scene
sys.path.insert(0, {str(Path(__file__).parent)!r})
from test_families import _digest, TINY
out = {{k: _digest(generate_scene(Path({str(tmp_path)!r}) / k, seed=11, kind=k, **TINY)) for k in {SUBPROCESS!r}}}
assert "skimage" not in sys.modules or sys.modules["skimage"] is None
print(json.dumps(out))
"""
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=REPO, timeout=300)
    assert res.returncode == 0, res.stderr[-2000:]
    assert json.loads(res.stdout.strip().splitlines()[-1]) == {k: family_digests[k] for k in SUBPROCESS}


@pytest.mark.parametrize("kind", ["repeat", "lowtex"])
def test_flat_family_depth_matches_ray_plane_intersection(kind):
    """The floor (top z = 0) and the back wall (front face y = wall_y) are planes: the rendered z-depth
    equals the brute-force intersection of each pixel-centre ray with them (float64)."""
    scene = build_scene(3, kind)
    K, E = make_cameras(scene, 2, (80, 64))
    r = render_view(scene, scene.raycasting_scene(), K, E[1], (80, 64), supersample=1)
    names = [o.name for o in scene.objects]
    R, t = E[1][:3, :3], E[1][:3, 3]
    C = -R.T @ t
    uu, vv = np.meshgrid(np.arange(80.0), np.arange(64.0))
    d = np.stack([uu, vv, np.ones_like(uu)], -1) @ np.linalg.inv(K).T @ R  # world directions, camera z = 1
    checked = 0
    for name, axis, level in (("floor", 2, 0.0), ("wall", 1, scene.layout["wall_y"])):
        on = r.geometry_ids == names.index(name)
        z = (level - C[axis]) / d[..., axis]
        assert on.sum() > 50, name
        np.testing.assert_allclose(r.depth[on], z[on], rtol=2e-5)
        checked += on.sum()
    assert checked > 0.3 * r.depth.size


def test_photometric_changes_between_views_keep_geometry(tmp_path):
    kw = dict(seed=5, kind="objects", num_views=4, size=(64, 48), gt_points=1000, gt_samples=20_000)
    a = generate_scene(tmp_path / "flat", photometric_jitter=0.0, **kw)
    b = generate_scene(tmp_path / "jit", photometric_jitter=1.5, **kw)
    gains, balances = [], []
    for v in range(4):
        da, db = read_pfm(a / "depths" / f"{v:08d}.pfm"), read_pfm(b / "depths" / f"{v:08d}.pfm")
        np.testing.assert_allclose(db, da, rtol=1e-7, atol=0)  # geometry untouched
        ia, ib = read_image(a / "images" / f"{v:08d}.png"), read_image(b / "images" / f"{v:08d}.png")
        ok = (ia > 0.05).all(-1) & (ia < 0.9).all(-1) & (ib < 0.98).all(-1)
        ratio = np.log(np.clip(ib[ok], 1e-3, 1)) - np.log(np.clip(ia[ok], 1e-3, 1))  # (n, 3)
        gains.append(np.median(ratio))
        balances.append(np.median(ratio[:, 0] - ratio[:, 2]))
        assert np.abs(ib - ia).mean() > 0.01  # each view's response differs from the identity
    assert np.ptp(gains) > 0.02 and np.ptp(balances) > 0.005  # and differs between views


def test_training_scene_options_cover_families_and_generate(tmp_path):
    opts = [training_scene_options(s) for s in range(60)]
    kinds = [o["kind"] for o in opts]
    assert set(kinds) == set(TRAINING_FAMILIES) and set(FAMILIES) <= set(kinds)
    assert max(kinds.count(k) for k in TRAINING_FAMILIES) - min(kinds.count(k) for k in TRAINING_FAMILIES) <= 1
    assert training_scene_options(17) == training_scene_options(17)
    assert len({o["texture_scale"] for o in opts}) == 60 and len({o["photometric_jitter"] for o in opts}) == 60
    for o in opts:
        extra = set(o) - {"seed", "kind", "num_views", "size"}
        assert extra <= set(DEFAULTS), extra
        assert 5 <= o["num_views"] <= 8 and o["seed"] in range(60)
    for o in opts[:6]:  # one of each family: the options are accepted and give a valid scene
        out = generate_scene(tmp_path / str(o["seed"]), **{**o, "size": (48, 32), "num_views": 2})
        assert (read_pfm(out / "depths" / "00000000.pfm") > 0).mean() > 0.2
    with pytest.raises(ValueError):
        training_scene_options(-1)


def test_wide_family_has_a_wide_depth_range(tmp_path):
    out = generate_scene(tmp_path / "wide", seed=2, kind="wide", **TINY)
    d = read_pfm(out / "depths" / "00000001.pfm")
    z = d[d > 0]
    assert np.quantile(z, 0.98) / np.quantile(z, 0.02) > 6


# ----------------------------------------------------------------------------- benchmarks/quality.py scoring


@pytest.fixture(scope="module")
def quality():
    spec = importlib.util.spec_from_file_location("quality", REPO / "benchmarks" / "quality.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_score_depth_ignores_invalid_gt(quality):
    gt = np.array([[2.0, 0.0], [np.nan, np.inf]])
    pred = np.array([[2.05, 2.0], [2.0, 2.0]])
    s = quality.score_depth(pred, gt, 2.0, 10.0, num_depth=5)
    assert s["n"] == 1 and s["within_1pct"] == 1.0 and s["mae"] == pytest.approx(0.05 / 8)
    assert np.isnan(quality.score_depth(pred, np.zeros((2, 2)), 2.0, 10.0)["mae"])


def test_score_depth_counts_missing(quality):
    gt = np.array([[2.0, 4.0, 8.0, 5.0]])
    pred = np.array([[2.05, 4.3, 0.0, 4.9]])
    s = quality.score_depth(pred, gt, 2.0, 10.0, num_depth=5)
    assert s["n"] == 4
    assert s["within_1pct"] == pytest.approx(1 / 4)  # errors 0.05, 0.3, missing, 0.1 vs 0.08
    # inverse errors 0.00610, 0.01744, missing, 0.00408 vs 0.2: three of four
    assert s["within_2int"] == pytest.approx(3 / 4)
    assert s["mae"] == pytest.approx((0.05 + 0.3 + 8.0 + 0.1) / 4 / 8.0)


def test_fill_row_holes_nearest_on_row(quality):
    d = np.array([[0.0, 3.0, 0.0, 0.0, 7.0, 0.0], [0.0, 0.0, 0.0, 0.0, 0.0, 0.0], [1.0, 0.0, 0.0, 0.0, 0.0, 2.0]])
    f = quality.fill_row_holes(d, d > 0)
    np.testing.assert_array_equal(f[0], [3, 3, 3, 7, 7, 7])  # a tie (x = 2 is 1 from 3, 2 from 7) is no tie
    np.testing.assert_array_equal(f[1], 0)  # no valid pixel: unchanged
    np.testing.assert_array_equal(f[2], [1, 1, 1, 2, 2, 2])  # x = 2: 2 vs 3 away; x = 3: 3 vs 2


def test_mask_scores_hand_computed(quality):
    mask = np.array([[1, 1, 0], [1, 1, 0]], dtype=bool)
    depth = np.array([[5.0, 0.0, 5.0], [7.0, 3.0, 5.0]])
    prob = np.array([[0.4, 0.9, 0.9], [0.29, 0.3, 0.9]])
    lo, hi = np.full((2, 3), 4.0), np.full((2, 3), 6.5)
    lo[1, 0] = np.nan
    s = quality.mask_scores(depth, prob, mask, lo, hi)
    assert s["mask_pixels"] == 4
    assert s["coverage"] == pytest.approx(2 / 4)  # (0, 0) p .4 and (1, 1) p .3; (0, 1) has no depth; .29 < .3
    assert s["in_hull"] == pytest.approx(1 / 4)  # only 5.0 at (0, 0); (1, 0) has no hull interval


def test_visual_hull_contains_a_sphere(quality):
    """Masks of a sphere from four cameras: the hull's interval on each mask pixel's ray contains the
    sphere's true front depth, and is not much longer than the sphere's chord there."""
    from rmvsnet.data.synthetic import look_at

    W, H = 64, 48
    K = np.array([[60.0, 0, 31.5], [0, 60.0, 23.5], [0, 0, 1]])
    centre, radius = np.array([0.1, -0.05, 0.0]), 0.5
    Es, masks, depths = [], [], []
    for az in (0.0, 0.5, 1.0, 1.6):
        c = 3.0 * np.array([np.sin(az), -np.cos(az), 0.4])
        E = look_at(c, np.zeros(3))
        rays = pinhole_rays(K, E, W, H).astype(np.float64)  # (H, W, 6); direction camera z = 1
        o, d = rays[..., :3], rays[..., 3:]
        oc = o - centre
        b = (oc * d).sum(-1)
        a = (d * d).sum(-1)
        disc = b * b - a * ((oc * oc).sum(-1) - radius**2)
        hit = disc > 0
        depths.append(np.where(hit, (-b - np.sqrt(np.clip(disc, 0, None))) / a, 0.0))
        masks.append(hit)
        Es.append(E)
    lo, hi = quality.visual_hull_intervals(masks, [K] * 4, Es, 2.0, 4.0, 0, (H // 2, W // 2), res=64)
    gt = depths[0][::2, ::2]  # depth-map grid at half resolution samples these image pixels (centres)
    m = masks[0][::2, ::2] & np.isfinite(lo)
    assert m.sum() > 0.8 * masks[0][::2, ::2].sum()
    assert ((gt[m] >= lo[m]) & (gt[m] <= hi[m])).mean() > 0.97
    assert np.median(hi[m] - lo[m]) < 4 * radius
