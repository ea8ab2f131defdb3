"""The DTU-training and BlendedMVS layouts, built from a synthetic render, read back like the plain one."""

import shutil

import numpy as np
import pytest
import torch

from rmvsnet.data.io import CamFile, read_cam, read_image, read_pfm, write_cam, write_image, write_pfm
from rmvsnet.data.scene import Scene
from rmvsnet.data.synthetic import generate_scene
from rmvsnet.geometry import intrinsics_scale


@pytest.fixture(scope="module")
def plain(tmp_path_factory):
    root = tmp_path_factory.mktemp("layouts") / "plain"
    generate_scene(root, seed=5, num_views=4, size=(64, 48), kind="ring", num_depth=32, gt_points=2000)
    return Scene.from_folder(root)


def test_dtu_training_layout(plain, tmp_path):
    root = tmp_path / "dtu"
    for v in plain.ids:
        view = plain.views[v]
        img = read_image(view.image_path)
        for light in range(7):
            write_image(root / "Rectified" / "scan4_train" / f"rect_{v + 1:03d}_{light}_r5000.png", img)
        cam = view.cam
        K4 = intrinsics_scale(torch.from_numpy(cam.intrinsic), 0.25).numpy()  # DTU training cams are at 1/4
        write_cam(root / "Cameras" / "train" / f"{v:08d}_cam.txt",
                  CamFile(cam.extrinsic, K4, cam.depth_min, cam.depth_interval, cam.depth_num, cam.depth_max))
        d = read_pfm(view.depth_path)
        write_pfm(root / "Depths" / "scan4_train" / f"depth_map_{v:04d}.pfm", d[2::4, 2::4])
    shutil.copy(plain.root / "pair.txt", root / "Cameras" / "pair.txt")
    dtu = Scene.dtu_train(root, 4, light=3)
    assert dtu.ids == plain.ids
    a, b = dtu.load_view(1), plain.load_view(1)
    assert np.allclose(a.K, b.K, atol=1e-9) and np.array_equal(a.E, b.E)
    assert np.array_equal(a.image, b.image) and a.depth.shape == b.depth.shape
    assert dtu.source_ids(0, 3) == plain.source_ids(0, 3)
    with pytest.raises(Exception, match="DTU training tree"):
        Scene.from_folder(root)


def test_blendedmvs_layout(plain, tmp_path):
    root = tmp_path / "5a3ca9cb270f0e3f14d0eddb"
    for v in plain.ids:
        view = plain.views[v]
        write_image(root / "blended_images" / f"{v:08d}.jpg", read_image(view.image_path))
        (root / "cams").mkdir(parents=True, exist_ok=True)
        shutil.copy(view.cam_path, root / "cams" / f"{v:08d}_cam.txt")
        write_pfm(root / "rendered_depth_maps" / f"{v:08d}.pfm", read_pfm(view.depth_path))
    shutil.copy(plain.root / "pair.txt", root / "cams" / "pair.txt")
    bl = Scene.from_folder(root)
    assert bl.ids == plain.ids
    a, b = bl.load_view(2), plain.load_view(2)
    assert np.array_equal(a.K, b.K) and np.array_equal(a.depth, b.depth)
    assert np.abs(a.image - b.image).mean() < 0.03  # JPEG
    assert read_cam(bl.views[2].cam_path).depth_max == pytest.approx(b.depth_max)


def test_resize_keeps_intrinsics_consistent(plain):
    a = plain.load_view(0)
    h = plain.load_view(0, scale=0.5)
    assert h.image.shape[:2] == (24, 32)
    assert np.allclose(h.K, intrinsics_scale(torch.from_numpy(a.K), 0.5).numpy())
