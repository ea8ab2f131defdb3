"""Direct photometric pose alignment (:mod:`rmvsnet.geometry.direct_alignment`) on a generated wide-baseline row
with its ground-truth depth maps, and SIFT matching along a known pose (:func:`rmvsnet.pipeline.sfm_dense.
guided_matches`) against brute-force correspondences."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from PIL import Image

from rmvsnet.data.io import read_cam, read_pfm
from rmvsnet.geometry import camera_centers, depth_to_points, intrinsics_scale
from rmvsnet.geometry.direct_alignment import _update, align_pose, normalise_locally
from tests._rigs import one_thread  # noqa: F401  (autouse: one torch thread)

synthetic = pytest.importorskip("rmvsnet.data.synthetic")

V, SIZE, LONG = 6, (256, 204), 128


def _load(root, v):
    """(image (3, h, w) at LONG px, K there, E, depth there) of view ``v``."""
    im = torch.from_numpy(np.asarray(Image.open(root / "images" / f"{v:08d}.png").convert("RGB"), np.float32) / 255)
    x = im.permute(2, 0, 1)
    H, W = x.shape[1:]
    h, w = round(H * LONG / W), LONG
    cam = read_cam(root / "cams" / f"{v:08d}_cam.txt")
    K = intrinsics_scale(torch.from_numpy(cam.intrinsic).double(), w / W, h / H)
    d = torch.from_numpy(np.ascontiguousarray(read_pfm(root / "depths" / f"{v:08d}.pfm"))).float()
    d = F.interpolate(d[None, None], size=(h, w), mode="nearest")[0, 0].double()
    return F.interpolate(x[None], size=(h, w), mode="area")[0], K, torch.from_numpy(cam.extrinsic).double(), d


@pytest.fixture(scope="module")
def row(tmp_path_factory):
    root = synthetic.generate_scene(tmp_path_factory.mktemp("align") / "s", seed=3, num_views=V, size=SIZE,
                                    kind="wide", gt_samples=500)
    return [_load(root, v) for v in range(V)]


def _refs(row, views):
    pts, imgs, uvs, Ks = [], [], [], []
    for r in views:
        img, K, E, d = row[r]
        ok = d > 0
        vv, uu = torch.nonzero(ok, as_tuple=True)
        pts.append(depth_to_points(d[None], K[None], E[None])[0][ok])
        uvs.append(torch.stack([uu, vv], -1).double())
        imgs.append(img)
        Ks.append(K)
    return torch.cat(pts), imgs, uvs, Ks


def _errors(E, E_true):
    dR = E[:3, :3] @ E_true[:3, :3].T
    angle = math.degrees(math.acos(max(-1.0, min(1.0, (float(torch.trace(dR)) - 1) / 2))))
    return angle, float((camera_centers(E[None]) - camera_centers(E_true[None])).norm())


def test_normalisation_ignores_gain_and_offset():
    x = torch.rand(1, 3, 20, 24, dtype=torch.float64)
    a, b = normalise_locally(x, floor=1e-4), normalise_locally(0.6 * x + 0.3, floor=1e-4 * 0.6)
    assert torch.allclose(a, b, atol=1e-6)


def test_alignment_converges_from_a_neighbours_pose_and_a_perturbed_one(row):
    """View 2 posed against the depths of views 1 and 3: from view 1's own pose (one baseline step off) and from
    the true pose turned by 2° and moved by a third of a step, it lands within 0.1° and 5 % of a step (measured
    0.02-0.03° / 1-3 % at 128 px); the cost there is well under the cost of the same photo mirrored left-right."""
    target, K, E_true, _ = row[2]
    pts, imgs, uvs, Ks = _refs(row, [1, 3])
    step = float((camera_centers(row[1][2][None]) - camera_centers(E_true[None])).norm())
    xi = torch.tensor([[math.radians(2.0), 0.0, 0.0, 0.33 * step, 0.0, 0.0]], dtype=torch.float64)
    starts = torch.stack([row[1][2], _update(E_true[None], xi)[0]])
    E, cost, inside = align_pose(target, K, pts, imgs, uvs, Ks, starts)
    for k in range(2):
        angle, dc = _errors(E[k], E_true)
        assert angle < 0.1 and dc < 0.05 * step, (k, angle, dc / step)
        assert inside[k] > 0.8
    _, cost_flipped, _ = align_pose(target.flip(-1), K, pts, imgs, uvs, Ks, starts)
    assert float(cost.max()) < 0.6 * float(cost_flipped.min()), (cost, cost_flipped)


def test_alignment_rejects_mismatched_references(row):
    """``points`` must hold exactly the references' pixels."""
    target, K, E_true, _ = row[2]
    pts, imgs, uvs, Ks = _refs(row, [1])
    with pytest.raises(ValueError, match="rows"):
        align_pose(target, K, pts[:-1], imgs, uvs, Ks, E_true[None])


def test_guided_matches_recover_true_correspondences_and_ignore_off_line_lookalikes():
    """Keypoints made by projecting random 3D points into two pinhole cameras, with random descriptors (b's a
    noisy copy of a's): the epipolar-guided matcher finds at least 90 % of the true pairs and nothing else, and a
    decoy with a's exact descriptor placed far off the epipolar line is never chosen."""
    pycolmap = pytest.importorskip("pycolmap")
    from rmvsnet.pipeline.sfm_dense import guided_matches

    rng = np.random.default_rng(0)
    cam = pycolmap.Camera(model="SIMPLE_PINHOLE", width=640, height=480, params=[500.0, 320.0, 240.0])
    E_a = np.eye(4)
    E_b = np.eye(4)
    c, s = math.cos(0.1), math.sin(0.1)
    E_b[:3, :3] = np.array([[c, 0, -s], [0, 1, 0], [s, 0, c]])
    E_b[:3, 3] = [-0.5, 0.02, 0.05]
    X = np.c_[rng.uniform(-1.5, 1.5, 300), rng.uniform(-1, 1, 300), rng.uniform(4, 8, 300)]

    def project(E):
        Xc = X @ E[:3, :3].T + E[:3, 3]
        return np.c_[500 * Xc[:, 0] / Xc[:, 2] + 320, 500 * Xc[:, 1] / Xc[:, 2] + 240]

    kp_a, kp_b = project(E_a), project(E_b) + rng.normal(0, 0.3, (300, 2))
    desc_a = rng.integers(0, 256, (300, 128)).astype(np.uint8)
    desc_b = np.clip(desc_a.astype(int) + rng.integers(-6, 7, (300, 128)), 0, 255).astype(np.uint8)
    perm = rng.permutation(300)  # b's keypoints in another order
    kp_b, desc_b = kp_b[perm], desc_b[perm]
    decoy = np.array([[kp_a[0, 0] + 200, kp_a[0, 1] - 150]])  # a's keypoint 0's descriptor, off its line
    kp_b = np.r_[kp_b, decoy]
    desc_b = np.r_[desc_b, desc_a[:1]]
    m = guided_matches(kp_a, desc_a, cam, E_a, kp_b, desc_b, cam, E_b)
    truth = {int(perm_i): j for j, perm_i in enumerate(perm)}  # a index → b index
    assert len(m) >= 270, len(m)
    assert all(truth[int(a)] == int(b) for a, b in m)
    assert 300 not in set(m[:, 1].tolist())
    assert len(set(m[:, 0].tolist())) == len(m) and len(set(m[:, 1].tolist())) == len(m)


def test_epipolar_distance_matches_the_fundamental_matrix_in_pixels():
    """``_epipolar_px`` (normalised coordinates, scaled by f) against the point-to-line distance under the
    fundamental matrix F = K⁻ᵀ E K⁻¹ in pixels, both ways, for random pinhole correspondences with noise."""
    from rmvsnet.pipeline.sfm_dense import _epipolar_px

    rng = np.random.default_rng(1)
    f, cx, cy = 480.0, 320.0, 240.0
    K = np.array([[f, 0, cx], [0, f, cy], [0, 0, 1.0]])
    E_a, E_b = np.eye(4), np.eye(4)
    c, s = math.cos(0.2), math.sin(0.2)
    E_b[:3, :3] = np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])
    E_b[:3, 3] = [0.7, -0.1, 0.2]
    X = np.c_[rng.uniform(-1, 1, 50), rng.uniform(-1, 1, 50), rng.uniform(3, 6, 50)]
    pa = X @ K.T
    pa = pa[:, :2] / pa[:, 2:]
    Xb = X @ E_b[:3, :3].T + E_b[:3, 3]
    pb = Xb @ K.T
    pb = pb[:, :2] / pb[:, 2:] + rng.normal(0, 2.0, (50, 2))
    T = E_b @ np.linalg.inv(E_a)
    t = T[:3, 3]
    Fm = np.linalg.inv(K).T @ (np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]]) @ T[:3, :3]) \
        @ np.linalg.inv(K)
    ha, hb = np.c_[pa, np.ones(50)], np.c_[pb, np.ones(50)]
    lb, la = ha @ Fm.T, hb @ Fm
    num = np.abs((hb * lb).sum(1))
    want = np.maximum(num / np.linalg.norm(lb[:, :2], axis=1), num / np.linalg.norm(la[:, :2], axis=1))
    got = _epipolar_px((pa - [cx, cy]) / f, (pb - [cx, cy]) / f, E_a, E_b, f, f)
    assert np.allclose(got, want, rtol=1e-9, atol=1e-9)
    assert want.max() > 1.0  # the noise shows
