"""`rmvsnet reconstruct PHOTOS_DIR -o OUT`: structure from motion into OUT/scene, then the reconstruction,
in one command; a re-run reuses the scene. Photos stored unrotated with an EXIF orientation tag reach
COLMAP and the scene upright."""

from __future__ import annotations

import contextlib
import io
import json
import shutil

import numpy as np
import pytest
import torch
from PIL import Image, ImageOps

from rmvsnet.cli import main
from rmvsnet.data import read_image
from rmvsnet.pipeline.pointcloud import read_ply

pytest.importorskip("pycolmap")
synthetic = pytest.importorskip("rmvsnet.data.synthetic")

NUM_VIEWS = 8
SIZE = (320, 256)
# fastest settings that still give a cloud: few planes, no refinement, 3 views per reference, one torch
# thread (on a shared, loaded machine two threads were 10x slower here)
FAST = ["--num-depth", "32", "--views", "3", "--no-refine", "--upsample", "1", "--threads", "1"]


def _run(argv: list[str]) -> tuple[int, str, str]:
    out, err = io.StringIO(), io.StringIO()
    threads = torch.get_num_threads()
    try:
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            rc = main(argv)
    finally:
        torch.set_num_threads(threads)  # --threads is process-wide
    return rc, out.getvalue(), err.getvalue()


@pytest.fixture(scope="module")
def photos_run(tmp_path_factory):
    root = tmp_path_factory.mktemp("photos")
    gt = synthetic.generate_scene(root / "gt", seed=0, num_views=NUM_VIEWS, size=SIZE, kind="objects",
                                  gt_samples=20000, gt_points=5000, supersample=1)
    photos = root / "photos"
    shutil.copytree(gt / "images", photos)  # images only: no cams/, no pair.txt
    # one photo as a camera held sideways stores it: pixels turned, EXIF orientation 6 (turn 90° clockwise)
    side = photos / "00000003.png"
    exif = Image.Exif()
    exif[0x0112] = 6
    Image.open(side).convert("RGB").transpose(Image.Transpose.ROTATE_90).save(photos / "00000003.jpg", quality=95,
                                                                              exif=exif)
    side.unlink()
    # one portrait photo (pixels turned, no tag): SfM reads it turned back, so all 8 share one camera
    portrait = photos / "00000005.png"
    Image.open(portrait).transpose(Image.Transpose.ROTATE_270).save(portrait)
    Image.fromarray(np.full((SIZE[1], SIZE[0], 3), 128, np.uint8)).save(photos / "zz_blank.png")  # no features
    out = root / "out"
    rc, stdout, stderr = _run(["reconstruct", str(photos), "-o", str(out), *FAST])
    return dict(root=root, photos=photos, out=out, rc=rc, stdout=stdout, stderr=stderr)


def test_photos_to_a_fused_cloud_in_one_command(photos_run):
    r = photos_run
    assert r["rc"] == 0, r["stderr"]
    scene = r["out"] / "scene"
    views = json.loads((scene / "views.json").read_text())
    cams = sorted((scene / "cams").glob("*_cam.txt"))
    assert len(cams) == len(views) >= NUM_VIEWS - 1  # one cam per registered view (SfM registers 8/8 here)
    names = {v["name"] for v in views.values()}
    assert names <= {p.name for p in r["photos"].iterdir()} - {"zz_blank.png"}
    assert "00000003.jpg" in names  # the sideways photo reached COLMAP upright, so it shares the camera
    assert "00000005.png" in names  # so did the portrait one, turned to landscape
    assert "one shared camera" in r["stderr"]
    for p in (scene / "images").iterdir():  # every scene image upright (landscape), as the MVS stage reads it
        with Image.open(p) as im:
            assert im.width > im.height, p.name
    assert "not registered: zz_blank.png" in r["stdout"]
    pts, _ = read_ply(r["out"] / "fused.ply")
    assert len(pts) > 500 and np.isfinite(pts).all()
    assert (r["out"] / "fused.png").exists()
    last = r["stdout"].strip().splitlines()[-1]
    assert f"{len(views)}/{NUM_VIEWS + 1} photos registered" in last and f"fused {len(pts)} points" in last
    assert "[1/5]" not in r["stdout"] and "[1/5]" in r["stderr"]  # SfM progress on stderr


def test_rerun_reuses_the_scene(photos_run):
    r = photos_run
    assert r["rc"] == 0, r["stderr"]
    marks = [r["out"] / "scene" / "sfm.json", r["out"] / "scene" / "colmap" / "database.db",
             r["out"] / "scene" / "cams" / "00000000_cam.txt"]
    before = [p.stat().st_mtime_ns for p in marks]
    rc, stdout, stderr = _run(["reconstruct", str(r["photos"]), "-o", str(r["out"]), *FAST])
    assert rc == 0, stderr
    assert [p.stat().st_mtime_ns for p in marks] == before  # no SfM again
    assert "[1/5]" not in stderr and "(SfM reused)" in stdout.splitlines()[-1]


def test_other_photos_for_the_same_out_is_one_line_error(photos_run, tmp_path):
    r = photos_run
    other = tmp_path / "other"
    shutil.copytree(r["photos"], other)
    next(iter(sorted(other.iterdir()))).unlink()
    rc, _, stderr = _run(["reconstruct", str(other), "-o", str(r["out"]), *FAST])
    assert rc == 2 and len(stderr.strip().splitlines()) == 1 and "other photos" in stderr


def test_folder_without_photos_is_one_line_error(tmp_path):
    (tmp_path / "empty").mkdir()
    (tmp_path / "empty" / "notes.txt").write_text("no photos here\n")
    rc, _, stderr = _run(["reconstruct", str(tmp_path / "empty"), "-o", str(tmp_path / "out")])
    assert rc == 2
    assert len(stderr.strip().splitlines()) == 1 and "no photos" in stderr and ".jpg" in stderr


@pytest.mark.parametrize("tag,transpose", [(6, Image.Transpose.ROTATE_90), (8, Image.Transpose.ROTATE_270)])
def test_exif_rotated_photo_is_written_upright(tmp_path, tag, transpose):
    from rmvsnet.data.photos import write_upright_photo

    # an upright landscape picture with structure that shows any turn or flip
    h, w = 96, 160
    yy, xx = np.mgrid[0:h, 0:w]
    up = np.stack([xx * 255 // w, yy * 255 // h, ((xx // 16 + yy // 16) % 2) * 200], -1).astype(np.uint8)
    # store the pixels as a camera held sideways would: the tag says how to turn them back.
    # EXIF 6 means "rotate 90° clockwise to view", so the stored pixels are the upright ones turned 90° counter-
    # clockwise (PIL's ROTATE_90); 8 is the opposite.
    stored = Image.fromarray(up).transpose(transpose)
    exif = Image.Exif()
    exif[0x0112] = tag
    exif[0x0110] = "TestCam"  # camera model: kept (with the focal length, COLMAP's prior)
    src = tmp_path / "sideways.jpg"
    stored.save(src, quality=95, exif=exif)
    assert Image.open(src).size == (h, w)
    dst = tmp_path / "out" / "sideways.jpg"
    assert write_upright_photo(src, dst) is True
    with Image.open(dst) as im:
        assert im.size == (w, h)
        assert im.getexif().get(0x0112, 1) == 1 and im.getexif().get(0x0110) == "TestCam"
    diff = np.abs(read_image(dst) - up.astype(np.float32) / 255)
    assert diff.mean() < 0.03  # two JPEG encodings at quality 95
    # the wrong turn is far off (the check can tell)
    wrong = np.asarray(Image.fromarray(up).transpose(Image.Transpose.ROTATE_180), dtype=np.float32) / 255
    assert np.abs(read_image(dst) - wrong).mean() > 0.1
    # an untagged photo is copied byte for byte
    plain = tmp_path / "plain.jpg"
    Image.fromarray(up).save(plain, quality=90)
    assert write_upright_photo(plain, tmp_path / "out" / "plain.jpg") is False
    assert (tmp_path / "out" / "plain.jpg").read_bytes() == plain.read_bytes()


@pytest.mark.parametrize("tag,transpose", [(6, Image.Transpose.ROTATE_90), (8, Image.Transpose.ROTATE_270),
                                           (5, Image.Transpose.TRANSPOSE), (7, Image.Transpose.TRANSVERSE)])
def test_exif_rotated_minority_photo_reaches_sfm_as_the_sensor_stored_it(tmp_path, tag, transpose):
    """A landscape sensor's photo tagged to show portrait, among landscape photos: SfM gets the stored pixels (the
    sensor's orientation, so the shared camera's principal point holds for it), not the upright ones turned a
    quarter anticlockwise, which for tag 8 would be upside down against the sensor."""
    from rmvsnet.data.photos import write_upright_photo

    h, w = 96, 160
    yy, xx = np.mgrid[0:h, 0:w]
    stored = np.stack([xx * 255 // w, yy * 255 // h, ((xx // 16 + yy // 16) % 2) * 200], -1).astype(np.uint8)
    exif = Image.Exif()
    exif[0x0112] = tag
    src = tmp_path / "portrait.jpg"
    Image.fromarray(stored).save(src, quality=95, exif=exif)
    upright = ImageOps.exif_transpose(Image.open(src))
    assert upright.size == (h, w)  # shown as portrait
    dst = tmp_path / "out" / "portrait.jpg"
    assert write_upright_photo(src, dst, quarter_turn=True) is True
    with Image.open(dst) as im:
        assert im.size == (w, h) and im.getexif().get(0x0112, 1) == 1
    got = read_image(dst)
    assert np.abs(got - stored.astype(np.float32) / 255).mean() < 0.03  # two JPEG encodings at quality 95
    turned_180 = np.asarray(Image.fromarray(stored).transpose(Image.Transpose.ROTATE_180), dtype=np.float32) / 255
    assert np.abs(got - turned_180).mean() > 0.1


def test_minority_orientation_is_turned_for_sfm(tmp_path):
    """Portrait photos among landscape ones (and EXIF-tagged ones) reach COLMAP turned to the majority
    orientation, the rest linked unchanged; an all-upright, one-orientation folder is read in place."""
    from rmvsnet.pipeline.sfm import _upright_photos

    rng = np.random.default_rng(0)
    src = tmp_path / "photos"
    src.mkdir()
    pixels = {}
    for n in ("a.png", "b.png", "c.png"):
        pixels[n] = rng.integers(0, 255, (24, 40, 3), dtype=np.uint8)
        Image.fromarray(pixels[n]).save(src / n)
    assert _upright_photos(src, ["a.png", "b.png", "c.png"], tmp_path / "staging0") == (src, [])
    pixels["p.png"] = rng.integers(0, 255, (40, 24, 3), dtype=np.uint8)  # portrait
    Image.fromarray(pixels["p.png"]).save(src / "p.png")
    names = ["a.png", "b.png", "c.png", "p.png"]
    staged, unknown = _upright_photos(src, names, tmp_path / "staging")
    assert staged == tmp_path / "staging" and sorted(p.name for p in staged.iterdir()) == names
    assert unknown == ["p.png"]  # turned without a tag: which way it had been turned is unknown
    for n in names[:3]:
        np.testing.assert_array_equal(np.asarray(Image.open(staged / n)), pixels[n])
    np.testing.assert_array_equal(np.asarray(Image.open(staged / "p.png")), np.rot90(pixels["p.png"]))
