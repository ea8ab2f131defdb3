"""Views of different sizes end to end: a rendered ring whose views are turned to portrait (pixels rotated
by 90°, cameras rotated about their optical axis) or cropped goes through depth, refinement, filtering and
fusion at each view's own size, and its cloud is as close to the ground truth as the same scene's at one size."""

from __future__ import annotations

import shutil

import numpy as np
import pytest
import torch

from rmvsnet.data.io import read_cam, read_image, read_pfm, write_cam, write_image, write_pfm
from rmvsnet.data.scene import Scene
from rmvsnet.data.synthetic import generate_scene
from rmvsnet.geometry import quarter_turn, quarter_turns_to_match
from rmvsnet.inference import infer
from rmvsnet.inference.engine import crop_views
from rmvsnet.pipeline.depth import DepthOptions
from rmvsnet.pipeline.evaluation import evaluate_clouds
from rmvsnet.pipeline.pointcloud import read_ply
from rmvsnet.pipeline.reconstruct import ReconstructOptions, reconstruct
from rmvsnet.pipeline.refine import RefinementConfig
from rmvsnet.weights import load_pretrained

SIZE = (128, 96)  # W, H of the rendered views
ROTATED = (1, 3)  # turned to portrait 96×128
CROPPED = {2: (8, 12)}  # view: (columns cut on the left, rows cut at the bottom)


def rotate_view_clockwise(image: np.ndarray, K: np.ndarray, E: np.ndarray):
    """(H, W, 3) image, K, world→camera E → the same view turned 90° clockwise (:func:`quarter_turn`)."""
    K2, E2 = quarter_turn(torch.from_numpy(K), torch.from_numpy(E), image.shape[0], image.shape[1])
    return np.ascontiguousarray(np.rot90(image, k=-1)), K2.numpy(), E2.numpy()


def test_quarter_turn_maps_projections_exactly():
    """New pixel (u', v') = (H − 1 − v, u) for every projected point, and the pixels follow np.rot90."""
    rng = np.random.default_rng(0)
    K = np.array([[100.0, 0, 60.3], [0, 90.0, 40.7], [0, 0, 1]])
    E = np.eye(4)
    E[:3, 3] = [0.1, -0.2, 0.3]
    img = rng.random((96, 128, 3))
    img2, K2, E2 = rotate_view_clockwise(img, K, E)
    X = rng.normal(size=(20, 3)) + [0, 0, 5]
    uv = lambda K_, E_: ((X @ E_[:3, :3].T + E_[:3, 3]) @ K_.T)[:, :2] / (X @ E_[:3, :3].T + E_[:3, 3])[:, 2:]  # noqa: E731
    u, v = uv(K, E).T
    u2, v2 = uv(K2, E2).T
    np.testing.assert_allclose(u2, 96 - 1 - v, atol=1e-9)
    np.testing.assert_allclose(v2, u, atol=1e-9)
    assert img2.shape == (128, 96, 3) and img2[5, 7, 0] == img[96 - 1 - 7, 5, 0]
    # the turn the pipeline applies to such a source to match an upright reference undoes it
    turns = int(quarter_turns_to_match(torch.from_numpy(E), torch.from_numpy(E2)))
    K3, E3 = quarter_turn(torch.from_numpy(K2), torch.from_numpy(E2), 128, 96, turns)
    assert turns == 3 and np.allclose(K3.numpy(), K) and np.allclose(E3.numpy(), E)


def test_crop_views_keeps_each_source_window_inside_its_own_map():
    """Sources of different sizes: each window lies in its own map and holds every in-bounds sample
    (brute force over the planes' projections of the crop's pixels)."""
    K = torch.tensor([[8.0, 0, 7.5], [0, 8.0, 5.5], [0, 0, 1]], dtype=torch.float64)
    Ks = torch.stack([K, K, K.clone()])
    Ks[2, 0, 2], Ks[2, 1, 2] = 5.5, 7.5
    E = torch.eye(4, dtype=torch.float64).repeat(3, 1, 1)
    E[1, 0, 3], E[2, 1, 3] = 0.3, -0.2
    feats = [torch.zeros(4, 12, 16), torch.zeros(4, 12, 16), torch.zeros(4, 16, 12)]  # (C, h, w)
    depths = torch.tensor([1.0, 1.5, 3.0], dtype=torch.float64)
    cv = crop_views(feats, Ks, E, depths, (2, 10, 3, 13))
    for src, K_src, v in zip(cv.sources, cv.K_srcs, (1, 2), strict=True):
        assert src.shape[-2] <= feats[v].shape[-2] and src.shape[-1] <= feats[v].shape[-1]
        x0, y0 = float(Ks[v, 0, 2] - K_src[0, 2]), float(Ks[v, 1, 2] - K_src[1, 2])
        vv, uu = torch.meshgrid(torch.arange(2, 10.0), torch.arange(3, 13.0), indexing="ij")
        rays = torch.stack([(uu - 7.5) / 8, (vv - 5.5) / 8, torch.ones_like(uu)], -1).double()
        for d in depths:
            p = (rays * d) @ E[v, :3, :3].T + E[v, :3, 3]
            q = p @ Ks[v].T
            u, w = q[..., 0] / q[..., 2], q[..., 1] / q[..., 2]
            h_v, w_v = feats[v].shape[-2:]
            inside = (u >= 0) & (u <= w_v - 1) & (w >= 0) & (w <= h_v - 1)
            assert bool(((u[inside] >= x0) & (u[inside] <= x0 + src.shape[-1] - 1)).all())
            assert bool(((w[inside] >= y0) & (w[inside] <= y0 + src.shape[-2] - 1)).all())


def test_engine_takes_views_of_different_sizes_and_rejects_non_streaming_models():
    from rmvsnet.errors import InputError
    from rmvsnet.models import RMVSNet, build_model

    net = RMVSNet().eval()
    K = torch.tensor([[32.0, 0, 15.5], [0, 32.0, 15.5], [0, 0, 1]]).expand(1, 3, 3, 3)
    E = torch.eye(4).repeat(1, 3, 1, 1)
    E[0, 1, 0, 3] = 0.1
    views = [torch.rand(1, 3, 32, 32), torch.rand(1, 3, 32, 48), torch.rand(1, 3, 48, 32)]
    out = infer(net, views, K, E, torch.linspace(1, 2, 4)[None], backend="torch")
    assert out["depth"].shape == (1, 8, 8) and bool(torch.isfinite(out["prob"]).all())
    with pytest.raises(InputError, match="different sizes need a streaming"):
        infer(build_model("zncc"), views, K, E, torch.linspace(1, 2, 4)[None])


def make_scenes(root):
    """``root/same``: a rendered 5-view ring at one size; ``root/mixed``: the same with views turned to
    portrait and cropped (images, cams and ground-truth depths)."""
    same = root / "same"
    generate_scene(same, seed=21, num_views=5, size=SIZE, kind="ring", num_depth=48, gt_points=20000)
    mixed = root / "mixed"
    shutil.copytree(same, mixed)
    for v in [*ROTATED, *CROPPED]:
        img_path = next((mixed / "images").glob(f"{v:08d}.*"))
        cam_path = mixed / "cams" / f"{v:08d}_cam.txt"
        img, cam = read_image(img_path), read_cam(cam_path)
        K, E = cam.intrinsic.copy(), cam.extrinsic.copy()
        if v in ROTATED:
            img, K, E = rotate_view_clockwise(img, K, E)
        else:
            left, bottom = CROPPED[v]
            img = img[: img.shape[0] - bottom, left:]
            K[0, 2] -= left
        write_image(img_path, img)
        depth_path = mixed / "depths" / f"{v:08d}.pfm"  # the ground-truth depth follows its image
        if depth_path.exists():
            gt = read_pfm(depth_path)
            if v in ROTATED:
                gt = np.ascontiguousarray(np.rot90(gt, k=-1))
            else:
                gt = np.ascontiguousarray(gt[: gt.shape[0] - CROPPED[v][1], CROPPED[v][0] :])
            write_pfm(depth_path, gt)
        cam.intrinsic, cam.extrinsic = K, E
        write_cam(cam_path, cam)
    return same, mixed


@pytest.fixture(scope="module")
def scenes(tmp_path_factory):
    return make_scenes(tmp_path_factory.mktemp("mixed"))


def test_mixed_size_scene_reconstructs_as_well_as_the_same_size_scene(scenes, tmp_path):
    same, mixed = scenes
    model = load_pretrained("gru")
    opts = ReconstructOptions(depth=DepthOptions(num_views=4, num_depth=48, refine=True,
                                                 refinement=RefinementConfig(upsample=2, iterations=5)))
    gt, _ = read_ply(same / "gt.ply")
    tau = 0.01 * float(np.linalg.norm(gt.max(0) - gt.min(0)))  # 1 % of the GT diagonal: these clouds are sparse
    metrics = {}
    for name, scene_dir in (("same", same), ("mixed", mixed)):
        out = tmp_path / name
        res = reconstruct(Scene.from_folder(scene_dir), out, model, opts, progress=False)
        pts, _ = read_ply(res.ply)
        metrics[name] = evaluate_clouds(pts, gt, tau=tau, max_dist=20 * tau)
        if name == "mixed":  # every map at its own view's size: portrait views give portrait maps
            for v in ROTATED:
                assert read_pfm(out / "depths" / f"{v:08d}_init.pfm").shape == (SIZE[0] // 4, SIZE[1] // 4)
                assert read_pfm(out / "depths" / f"{v:08d}_refined.pfm").shape == (SIZE[0] // 2, SIZE[1] // 2)
            left, bottom = CROPPED[2]
            assert read_pfm(out / "depths" / "00000002_init.pfm").shape == ((SIZE[1] - bottom) // 4,
                                                                             (SIZE[0] - left) // 4)
    s, m = metrics["same"], metrics["mixed"]
    print({k: (round(s[k], 4), round(m[k], 4)) for k in ("accuracy", "completeness", "fscore")})
    # the same metric as the same-size scene; the crop removes 19 % of view 2's pixels, so the mixed cloud may be
    # a little less complete (measured: F 0.333 vs 0.361, accuracy 0.0149 vs 0.0144)
    assert s["fscore"] > 0.25
    assert m["fscore"] >= 0.85 * s["fscore"]
    assert m["accuracy"] <= 1.25 * s["accuracy"]
    assert m["completeness"] <= 1.2 * s["completeness"]
