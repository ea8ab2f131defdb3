"""The readers on inputs a new user brings: malformed PLY clouds, every image mode, text files with a
UTF-8 byte-order mark, upper-case image suffixes; and error lines that name the file (a full disk,
a ground truth too small to compute a default threshold)."""

from __future__ import annotations

import builtins
import errno
import json
from pathlib import Path

import numpy as np
import pytest
from _robustness_corpus import FAST, assert_user_error, copy_scene, output_pfms, run_cli, template_scene
from PIL import Image

import rmvsnet.data.io as io
from rmvsnet.data.benchmarks import (
    read_alignment,
    read_crop_volume,
    read_frame_mapping,
    read_meshlab_project,
    read_trajectory_log,
)
from rmvsnet.data.io import atomic_path, read_cam, read_image, read_pair
from rmvsnet.data.scene import Scene
from rmvsnet.errors import InputError
from rmvsnet.pipeline.pointcloud import read_ply, write_ply

BOM = b"\xef\xbb\xbf"


@pytest.fixture(scope="module")
def template(tmp_path_factory) -> Path:
    return template_scene(tmp_path_factory)


# ----------------------------------------------------------------------------- PLY

HEAD = "ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\nproperty float y\nproperty float z\nend_header\n"
BIN_HEAD = b"ply\nformat binary_little_endian 1.0\nelement vertex 2\nproperty float x\nproperty float y\n" \
           b"property float z\nend_header\n"
TWO = np.array([[0.0, 1.0, 2.0], [3.0, 4.0, 5.0]], dtype="<f4").tobytes()

MALFORMED = {  # name -> (file bytes, a phrase of the error)
    "binary count too high": (BIN_HEAD.replace(b"vertex 2", b"vertex 3") + TWO, "truncated"),
    "binary count too low": (BIN_HEAD.replace(b"vertex 2", b"vertex 1") + TWO, "bytes after"),
    "binary short body": (BIN_HEAD + TWO[:-1], "truncated"),
    "ascii count too high": ((HEAD.replace("vertex 2", "vertex 3") + "0 1 2\n3 4 5\n").encode(), "truncated"),
    "ascii count too low": ((HEAD.replace("vertex 2", "vertex 1") + "0 1 2\n3 4 5\n").encode(), "lines after"),
    "ascii short line": ((HEAD + "0 1 2\n3 4\n").encode(), "expected 3"),
    "ascii not a number": ((HEAD + "0 1 2\n3 four 5\n").encode(), "non-numeric"),
    "garbage header line": ((HEAD.replace("end_header", "hello world\nend_header") + "0 1 2\n3 4 5\n").encode(),
                            "unexpected header line"),
    "binary garbage in header": (BIN_HEAD.replace(b"property float y", b"\x00\xff\xfe garbage") + TWO, "header"),
    "unknown property type": ((HEAD.replace("float y", "float16 y") + "0 1 2\n3 4 5\n").encode(), "float16"),
    "no end_header": (b"ply\nformat ascii 1.0\nelement vertex 2\n", "end_header"),
    "no format": ((HEAD.replace("format ascii 1.0\n", "") + "0 1 2\n3 4 5\n").encode(), "format"),
    "format 2.0": ((HEAD.replace("1.0", "2.0") + "0 1 2\n3 4 5\n").encode(), "format"),
    "no z": ((HEAD.replace("property float z\n", "") + "0 1\n3 4\n").encode(), "'z'"),
    "nan": ((HEAD + "0 1 2\nnan 4 5\n").encode(), "non-finite"),
    "inf binary": (BIN_HEAD + np.array([[0, 1, 2], [np.inf, 4, 5]], "<f4").tobytes(), "non-finite"),
    "zero vertices": (BIN_HEAD.replace(b"vertex 2", b"vertex 0"), "no points"),
    "negative count": ((HEAD.replace("vertex 2", "vertex -2") + "0 1 2\n3 4 5\n").encode(), "element"),
    "not a ply": (b"solid cube\nfacet normal 0 0 1\n", "'ply'"),
}


@pytest.mark.parametrize("name", sorted(MALFORMED))
def test_malformed_ply_is_an_error_naming_the_file(tmp_path, name):
    raw, phrase = MALFORMED[name]
    path = tmp_path / "cloud.ply"
    path.write_bytes(raw)
    with pytest.raises(InputError) as e:
        read_ply(path)
    assert str(e.value).startswith(f"{path}: ") and phrase in str(e.value)


def test_ply_reader_agrees_with_open3d_both_ways(tmp_path):
    """Our reader on Open3D's files (double coordinates, normals, colours; binary and ASCII) and
    Open3D on ours give the same points (float32 on our side: 1e-6) and colours (1/255)."""
    import open3d as o3d

    rng = np.random.default_rng(3)
    pts, cols = rng.random((30, 3)), rng.random((30, 3))
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    cloud.colors, cloud.normals = o3d.utility.Vector3dVector(cols), o3d.utility.Vector3dVector(pts)
    for ascii_ in (False, True):
        o3d.io.write_point_cloud(str(tmp_path / "o3d.ply"), cloud, write_ascii=ascii_)
        got, gcol = read_ply(tmp_path / "o3d.ply")
        assert np.abs(got - pts).max() < 1e-6 and np.abs(gcol - cols).max() <= 1 / 255
    write_ply(tmp_path / "ours.ply", pts, cols, pts)
    back = o3d.io.read_point_cloud(str(tmp_path / "ours.ply"))
    assert np.abs(np.asarray(back.points) - pts).max() < 1e-6
    assert np.abs(np.asarray(back.colors) - cols).max() <= 0.5 / 255 + 1e-9 and back.has_normals()


def test_evaluate_truncated_binary_ply_exits_2(template, tmp_path, capsys):
    """The report's case: a cloud cut in half was scored on made-up points. Now: exit 2, one line."""
    pred = tmp_path / "pred.ply"
    write_ply(pred, np.random.default_rng(0).random((100, 3)) + 10)
    raw = pred.read_bytes()
    pred.write_bytes(raw[: len(raw) // 2])
    rc, out, err = run_cli(capsys, ["evaluate", pred, template / "gt.ply", "--tau", "0.04"])
    assert_user_error(rc, err, pred, match="truncated")
    assert "precision" not in out


# ----------------------------------------------------------------------------- images


def _rgb8(seed=0, h=10, w=12) -> np.ndarray:
    """An 8-bit RGB test picture: 16 distinct colours (so a palette holds it exactly)."""
    rng = np.random.default_rng(seed)
    colours = rng.integers(0, 256, (16, 3), dtype=np.uint8)
    return colours[rng.integers(0, 16, (h, w))]


def _reference(tmp_path, rgb: np.ndarray) -> np.ndarray:
    """What the same picture written as 8-bit RGB PNG reads as."""
    Image.fromarray(rgb, "RGB").save(tmp_path / "ref.png")
    return read_image(tmp_path / "ref.png")


def _write_mode(path: Path, mode: str, rgb: np.ndarray) -> np.ndarray:
    """Write ``rgb`` (or its gray / bit version) in ``mode``; returns the 8-bit RGB it stands for."""
    import tifffile

    gray = rgb[..., 0]
    as_rgb = np.repeat(gray[..., None], 3, axis=2)
    if mode == "L":
        Image.fromarray(gray, "L").save(path)
    elif mode == "I;16":  # 16-bit grayscale PNG: g * 257 is g / 255 of full scale
        Image.fromarray(gray.astype(np.uint16) * 257).save(path)
        assert Image.open(path).mode.startswith("I")
    elif mode == "RGB16":  # 16-bit RGB PNG, written by OpenCV (Pillow cannot write it)
        import cv2

        assert cv2.imwrite(str(path), (rgb.astype(np.uint16) * 257)[..., ::-1])
        return rgb
    elif mode == "P":
        Image.fromarray(rgb, "RGB").quantize(16, method=Image.Quantize.MAXCOVERAGE).save(path)
        assert Image.open(path).mode == "P"
        return np.asarray(Image.open(path).convert("RGB"))  # the palette is exact for 16 colours; checked below
    elif mode == "LA":
        Image.fromarray(np.dstack([gray, np.arange(gray.size, dtype=np.uint8).reshape(gray.shape)]), "LA").save(path)
    elif mode == "RGBA":
        Image.fromarray(np.dstack([rgb, np.full(gray.shape, 7, np.uint8)]), "RGBA").save(path)
        return rgb
    elif mode == "1":
        bits = gray > 127
        Image.fromarray(bits).convert("1").save(path)
        return np.repeat((bits * 255).astype(np.uint8)[..., None], 3, axis=2)
    elif mode == "CMYK":  # K = 0, C = 255 - R ...: the exact inverse of Pillow's CMYK -> RGB
        tifffile.imwrite(path, np.dstack([255 - rgb, np.zeros_like(gray)]), photometric="separated")
        return rgb
    elif mode == "F":
        tifffile.imwrite(path, gray.astype(np.float32) / 255)
    elif mode == "I32":
        tifffile.imwrite(path, gray.astype(np.int32) * 257)
    return as_rgb


@pytest.mark.parametrize("mode", ["L", "I;16", "RGB16", "P", "LA", "RGBA", "1", "CMYK", "F", "I32"])
def test_every_image_mode_reads_as_its_8bit_rgb(tmp_path, mode):
    """Each mode against the same picture written as 8-bit RGB: equal within 1e-6 (16-bit values are
    8-bit values times 257, so the scaling by 65535 must be exact); alpha is dropped."""
    rgb = _rgb8()
    suffix = ".tif" if mode in ("CMYK", "F", "I32") else ".png"
    path = tmp_path / f"img{suffix}"
    expected = _write_mode(path, mode, rgb)
    if mode == "P":
        assert len(np.unique(expected.reshape(-1, 3), axis=0)) == len(np.unique(rgb.reshape(-1, 3), axis=0))
    got = read_image(path)
    assert got.shape == (*rgb.shape[:2], 3) and got.dtype == np.float32
    np.testing.assert_allclose(got, _reference(tmp_path, expected), atol=1e-6)


@pytest.mark.parametrize("kind", ["float above 1", "float nan", "int32 beyond 16 bits"])
def test_image_values_out_of_range_are_refused(tmp_path, template, capsys, kind):
    """A float or 32-bit image the reader cannot scale: one line naming the file, at validation."""
    import tifffile

    scene = copy_scene(template, tmp_path / "scene")
    a = np.full((48, 64), 0.5, np.float32)
    if kind == "float above 1":
        a[3, 4] = 2.0
    elif kind == "float nan":
        a[3, 4] = np.nan
    else:
        a = np.full((48, 64), 70000, np.int32)
    bad = scene / "images" / "00000003.tif"
    (scene / "images" / "00000003.png").unlink()
    tifffile.imwrite(bad, a)
    with pytest.raises(InputError, match="expected"):
        read_image(bad)
    out = tmp_path / "out"
    rc, _, err = run_cli(capsys, ["depth", scene, "-o", out, *FAST])
    assert_user_error(rc, err, bad, out)


# ----------------------------------------------------------------------------- byte-order marks


def test_bom_in_cam_and_pair_is_accepted(template, tmp_path):
    for name in ("cams/00000000_cam.txt", "pair.txt"):
        src = template / name
        dst = tmp_path / Path(name).name
        dst.write_bytes(BOM + src.read_bytes().replace(b"\n", b"\r\n"))
    a, b = read_cam(template / "cams/00000000_cam.txt"), read_cam(tmp_path / "00000000_cam.txt")
    assert np.array_equal(a.extrinsic, b.extrinsic) and np.array_equal(a.intrinsic, b.intrinsic)
    assert (a.depth_min, a.depth_max) == (b.depth_min, b.depth_max)
    assert read_pair(tmp_path / "pair.txt") == read_pair(template / "pair.txt")


def test_bom_in_a_whole_scene_runs(template, tmp_path, capsys):
    scene = copy_scene(template, tmp_path / "scene")
    for p in [scene / "pair.txt", *sorted((scene / "cams").iterdir())]:
        p.write_bytes(BOM + p.read_bytes())
    rc, _, err = run_cli(capsys, ["depth", scene, "-o", tmp_path / "out", *FAST, "--ref", "0"])
    assert rc == 0, err
    assert len(output_pfms(tmp_path / "out")) == 2


BENCHMARK_TEXTS = {  # reader, file name, text
    "trajectory": (read_trajectory_log, "t.log", "0 0 0\n1 0 0 2\n0 1 0 3\n0 0 1 4\n0 0 0 1\n"),
    "alignment": (read_alignment, "a_trans.txt", "1 0 0 2\n0 1 0 3\n0 0 1 4\n0 0 0 1\n"),
    "crop": (read_crop_volume, "c.json", json.dumps({"class_name": "SelectionPolygonVolume", "orthogonal_axis": "Y",
                                                     "axis_min": -1, "axis_max": 2,
                                                     "bounding_polygon": [[0, 5, 0], [1, 5, 0], [1, 5, 3]]})),
    "mapping": (read_frame_mapping, "m.txt", "2\n5\n1 1\n2 4\n"),
    "meshlab": (read_meshlab_project, "scan_alignment.mlp",
                '<MeshLabProject><MeshGroup><MLMesh label="a" filename="a.ply"><MLMatrix44>1 0 0 5 0 1 0 0 0 0 1 0 '
                "0 0 0 1</MLMatrix44></MLMesh></MeshGroup></MeshLabProject>"),
}


def _same(a, b) -> bool:
    if isinstance(a, np.ndarray):
        return np.array_equal(a, b)
    if isinstance(a, list | tuple):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b, strict=True))
    if hasattr(a, "__dataclass_fields__"):
        return all(_same(getattr(a, k), getattr(b, k)) for k in a.__dataclass_fields__)
    return a == b


@pytest.mark.parametrize("kind", sorted(BENCHMARK_TEXTS))
def test_bom_in_benchmark_text_files(tmp_path, kind):
    reader, name, text = BENCHMARK_TEXTS[kind]
    plain, marked = tmp_path / "plain", tmp_path / "bom"
    plain.mkdir(), marked.mkdir()
    (plain / name).write_text(text)
    (marked / name).write_bytes(BOM + text.encode())
    a, b = reader(plain / name), reader(marked / name)
    if kind == "meshlab":  # paths resolve against each project's folder
        a, b = [(p.name, m) for p, m in a], [(p.name, m) for p, m in b]
    assert _same(a, b)


def test_bom_in_colmap_text_model(tmp_path):
    from rmvsnet.data.colmap import read_model

    texts = {"cameras.txt": "# camera list\n1 PINHOLE 100 80 50 50 50 40\n",
             "images.txt": "# image list\n1 1 0 0 0 0.5 0 0 1 a.png\n\n",
             "points3D.txt": "# points\n"}
    for d, bom in (("plain", b""), ("bom", BOM)):
        (tmp_path / d).mkdir()
        for name, text in texts.items():
            (tmp_path / d / name).write_bytes(bom + text.encode())
    a, b = read_model(tmp_path / "plain")[0], read_model(tmp_path / "bom")[0]
    assert (b.num_cameras(), b.num_images()) == (1, 1)
    assert np.array_equal(a.cameras[1].params, b.cameras[1].params)
    assert b.images[1].name == "a.png"
    assert sorted(p.name for p in (tmp_path / "bom").iterdir()) == sorted(texts)  # input left as it was
    assert (tmp_path / "bom" / "cameras.txt").read_bytes().startswith(BOM)


# ----------------------------------------------------------------------------- upper-case suffixes


@pytest.mark.parametrize("suffix", [".PNG", ".Png", ".JPG", ".JPEG", ".TIF"])
def test_upper_case_image_suffix_is_found(template, tmp_path, capsys, suffix):
    scene = copy_scene(template, tmp_path / "scene")
    for p in sorted((scene / "images").iterdir()):
        fmt = {".PNG": "PNG", ".Png": "PNG", ".TIF": "TIFF"}.get(suffix, "JPEG")
        with Image.open(p) as im:
            im.convert("RGB").save(p.with_name(p.stem + suffix), format=fmt, quality=95)
        p.unlink()
    loaded = Scene.from_folder(scene)
    assert sorted(v.image_path.suffix for v in loaded.views.values()) == [suffix] * 4
    ref = read_image(template / "images" / "00000002.png")
    got = loaded.load_view(2).image
    assert np.abs(got - ref).mean() < (0.02 if "J" in suffix else 1e-6)  # JPEG at quality 95
    if suffix == ".PNG":
        rc, _, err = run_cli(capsys, ["depth", scene, "-o", tmp_path / "out", *FAST, "--ref", "0"])
        assert rc == 0, err


# ----------------------------------------------------------------------------- error lines name the file


def test_disk_full_inside_atomic_writer_names_the_target(tmp_path):
    """A real ENOSPC (a write to /dev/full inside the writer's body) comes out with the target's name."""
    target = tmp_path / "out.pfm"
    with pytest.raises(OSError) as e, atomic_path(target), open("/dev/full", "wb") as f:
        f.write(b"x" * 100_000)
    assert e.value.errno == errno.ENOSPC and e.value.filename == str(target)
    assert list(tmp_path.iterdir()) == []  # no temp file, no partial target


def test_disk_full_during_depth_names_the_file(template, tmp_path, capsys, monkeypatch):
    """The writers' files land on a full disk (opened on /dev/full): one line naming the map being
    written, exit 2, no PFM left behind."""
    real_open = builtins.open

    def full_disk_open(file, mode="r", *args, **kwargs):
        return real_open("/dev/full", mode, *args, **kwargs) if "w" in mode else real_open(file, mode, *args, **kwargs)

    monkeypatch.setattr(io, "open", full_disk_open, raising=False)  # only rmvsnet.data.io's writers see it
    out = tmp_path / "out"
    rc, _, err = run_cli(capsys, ["depth", template, "-o", out, *FAST, "--ref", "0"])
    line = assert_user_error(rc, err, out / "depths" / "00000000_init.pfm", out, match="no space left on device")
    assert ".00000000_init.pfm." not in line  # the target, not the hidden temp file
    assert not any(p.name.startswith(".") for p in out.rglob("*"))


@pytest.mark.parametrize("n", [1, 2])
def test_evaluate_with_a_degenerate_ground_truth_names_it(template, tmp_path, capsys, n):
    gt = tmp_path / "gt.ply"
    write_ply(gt, np.tile([[0.0, 0.0, 1.0]], (n, 1)))
    rc, out, err = run_cli(capsys, ["evaluate", template / "gt.ply", gt])
    assert_user_error(rc, err, gt, match="--tau")
    rc, out, err = run_cli(capsys, ["evaluate", template / "gt.ply", gt, "--tau", "0.1"])  # defined with a tau
    assert rc == 0, err
