"""A corpus of bad inputs, built from one small generated scene: every case must end ``rmvsnet depth``
(or the command named) with exit code 2 and one line ``rmvsnet: error: <file>: <what; expected>``
that names the offending file, no traceback, and no output written.

The broken file is the LAST view's where the case allows, so a pass also shows that the whole scene
is validated before anything is computed.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
from _robustness_corpus import (
    FAST,
    assert_user_error,
    copy_scene,
    output_pfms,
    run_cli,
    run_subprocess,
    template_scene,
)
from PIL import Image

from rmvsnet.cli import _guard, main
from rmvsnet.errors import InputError

LAST = 3  # the template has views 0..3


@pytest.fixture(scope="module")
def template(tmp_path_factory) -> Path:
    return template_scene(tmp_path_factory)


@pytest.fixture
def scene(template, tmp_path) -> Path:
    return copy_scene(template, tmp_path / "scene")


# ----------------------------------------------------------------------------- mutations


def cam_path(scene: Path, v: int = LAST) -> Path:
    return scene / "cams" / f"{v:08d}_cam.txt"


def image_path(scene: Path, v: int = LAST) -> Path:
    return scene / "images" / f"{v:08d}.png"


def gt_path(scene: Path, v: int = LAST) -> Path:
    return scene / "depths" / f"{v:08d}.pfm"


def edit_cam(fn: Callable[[list[list[str]]], None], v: int = LAST) -> Callable[[Path], Path]:
    """A mutation of view ``v``'s cam.txt: ``fn`` edits the token rows (0 'extrinsic', 1-4 E, 5 'intrinsic',
    6-8 K, 9 the depth line) in place."""

    def mutate(scene: Path) -> Path:
        p = cam_path(scene, v)
        rows = [ln.split() for ln in p.read_text().splitlines() if ln.strip()]
        fn(rows)
        p.write_text("\n".join(" ".join(r) for r in rows) + "\n")
        return p

    return mutate


def _set(r: int, c: int, value: str):
    def fn(rows):
        rows[r][c] = value

    return fn


def _scale_row(r: int, f: float):
    def fn(rows):
        rows[r][:3] = [repr(float(t) * f) for t in rows[r][:3]]

    return fn


def _negate_row(r: int):
    def fn(rows):
        rows[r] = [repr(-float(t)) for t in rows[r]]

    return fn


def _depth_line(text: str):
    def fn(rows):
        rows[9] = text.split()

    return fn


def _drop(r: int, c: int | None = None):
    def fn(rows):
        if c is None:
            del rows[r]
        else:
            del rows[r][c]

    return fn


def write_file(rel: str, data: bytes | str) -> Callable[[Path], Path]:
    def mutate(scene: Path) -> Path:
        p = scene / rel
        p.write_bytes(data.encode() if isinstance(data, str) else data)
        return p

    return mutate


def remove(rel: str) -> Callable[[Path], Path]:
    def mutate(scene: Path) -> Path:
        (scene / rel).unlink()
        return scene / rel

    return mutate


def edit_pair(fn: Callable[[list[list[str]]], None]) -> Callable[[Path], Path]:
    def mutate(scene: Path) -> Path:
        p = scene / "pair.txt"
        rows = [ln.split() for ln in p.read_text().splitlines() if ln.strip()]
        fn(rows)
        p.write_text("\n".join(" ".join(r) for r in rows) + "\n")
        return p

    return mutate


def truncate(rel: str, fraction: float = 0.5) -> Callable[[Path], Path]:
    def mutate(scene: Path) -> Path:
        p = scene / rel
        raw = p.read_bytes()
        p.write_bytes(raw[: int(len(raw) * fraction)])
        return p

    return mutate


def resize_image(v: int, size: tuple[int, int]) -> Callable[[Path], Path]:
    def mutate(scene: Path) -> Path:
        p = image_path(scene, v)
        with Image.open(p) as im:
            im.convert("RGB").resize(size, Image.BILINEAR).save(p)
        return p

    return mutate


def write_pfm_raw(rel: str, header: bytes, data: bytes) -> Callable[[Path], Path]:
    return write_file(rel, header + data)


def _same_camera_everywhere(scene: Path) -> None:
    for v in range(LAST):
        shutil.copy(cam_path(scene), cam_path(scene, v))


PAIR_NO_SOURCE = "4\n0\n0\n1\n1 0 5.0\n2\n1 0 5.0\n3\n1 0 5.0\n"
BODY = np.zeros((48, 64), "<f4").tobytes()

# (case id, mutation returning the file the message must name, a phrase the message must hold)
CASES = [
    # cam.txt
    ("cam-missing", remove(f"cams/{LAST:08d}_cam.txt"), "not found"),
    ("cam-empty", write_file(f"cams/{LAST:08d}_cam.txt", ""), "missing 'extrinsic'"),
    ("cam-binary", write_file(f"cams/{LAST:08d}_cam.txt", b"\xff\xfe\x00garbage\x9c"), "not a text file"),
    ("cam-too-few-numbers-extrinsic", edit_cam(_drop(2, 3)), "expected 4 rows of 4"),
    ("cam-too-few-rows-intrinsic", edit_cam(_drop(8)), "expected 3 rows of 3"),
    ("cam-non-numeric", edit_cam(_set(7, 0, "eighty")), "non-numeric"),
    ("cam-nan", edit_cam(_set(7, 2, "nan")), "non-finite"),
    ("cam-inf", edit_cam(_set(1, 3, "inf")), "non-finite"),
    ("cam-rotation-not-orthonormal", edit_cam(_scale_row(1, 1.5)), "orthonormal"),
    ("cam-rotation-det-negative", edit_cam(_negate_row(3)), "det +1"),
    ("cam-focal-zero", edit_cam(_set(6, 0, "0")), "focal"),
    ("cam-focal-negative", edit_cam(_set(7, 1, "-80")), "focal"),
    ("cam-last-row", edit_cam(_set(4, 0, "0.5")), "0 0 0 1"),
    ("cam-depth-min-ge-max", edit_cam(_depth_line("3.0 0.1 16 2.0")), "d_min < d_max"),
    ("cam-depth-min-eq-max", edit_cam(_depth_line("2.0 0.0 16 2.0")), "d_min < d_max"),
    ("cam-depth-min-zero", edit_cam(_depth_line("0 0.1 16 3.0")), "d_min < d_max"),
    ("cam-depth-min-negative", edit_cam(_depth_line("-1 3.0")), "d_min < d_max"),
    ("cam-depth-interval-negative", edit_cam(_depth_line("1.5 -0.1")), "interval"),
    ("cam-depth-num-fraction", edit_cam(_depth_line("1.5 0.1 2.5")), "DEPTH_NUM"),
    ("cam-depth-line-missing", edit_cam(_drop(9)), "no depth line"),
    ("cam-depth-only-min", edit_cam(_depth_line("1.5")), "only DEPTH_MIN"),
    ("cam-depth-too-many", edit_cam(_depth_line("1 2 3 4 5")), "expected 1-4"),
    ("cam-principal-point-outside", edit_cam(_set(6, 2, "200.0")), "principal point"),
    # camera values float32 cannot compute with, or without parallax: they gave a constant depth and exit 0
    ("cam-translation-beyond-float32", edit_cam(_set(1, 3, "1e39")), "float32"),
    ("cam-focal-beyond-float32", edit_cam(_set(6, 0, "1e39")), "float32"),
    ("cam-depth-max-beyond-float32", edit_cam(_depth_line("1.5 1e39")), "float32"),
    ("cam-depth-min-tiny", edit_cam(_depth_line("1e-40 3.0")), "DEPTH_MIN"),
    ("cam-focal-tiny", edit_cam(_set(6, 0, "1e-30")), "field of view"),
    ("cam-fy-tiny", edit_cam(_set(7, 1, "1e-30")), "field of view"),
    ("cam-absurdly-far-behind-its-sources", edit_cam(_set(3, 3, "1e11")), "lies behind every one of its source"),
    ("cam-all-identical", lambda s: (_same_camera_everywhere(s), cam_path(s, 0))[-1], "no parallax"),
    ("cam-is-directory", lambda s: (cam_path(s).unlink(), cam_path(s).mkdir(), cam_path(s))[-1], "directory"),
    # pair.txt
    ("pair-missing", remove("pair.txt"), "not found"),
    ("pair-empty", write_file("pair.txt", ""), "empty"),
    ("pair-truncated", truncate("pair.txt", 0.6), "truncated"),
    ("pair-count-too-big", edit_pair(_set(0, 0, "5")), "declares 5 views"),
    ("pair-count-too-small", edit_pair(_set(0, 0, "3")), "unexpected tokens"),
    ("pair-count-zero", write_file("pair.txt", "0\n"), "0 views"),
    ("pair-count-negative", write_file("pair.txt", "-4\n"), "non-negative"),
    ("pair-count-non-integer", write_file("pair.txt", "four\n"), "integer"),
    ("pair-source-count-too-big", edit_pair(_set(8, 0, "9")), "declares 9 sources"),
    ("pair-self-reference", edit_pair(_set(2, 1, "0")), "itself"),
    ("pair-missing-view-id", edit_pair(_set(8, 1, "7")), "source view 7"),
    ("pair-view-without-files", lambda s: (write_file("pair.txt", "1\n9\n1 0 1.0\n")(s), image_path(s, 9))[-1],
     "no image"),
    ("pair-duplicate-view", edit_pair(_set(7, 0, "0")), "twice"),
    ("pair-duplicate-source", edit_pair(lambda r: r[8].__setitem__(3, r[8][1])), "twice"),
    ("pair-score-non-numeric", edit_pair(_set(2, 2, "high")), "numeric score"),
    ("pair-score-nan", edit_pair(_set(2, 2, "nan")), "non-finite"),
    ("pair-no-source", write_file("pair.txt", PAIR_NO_SOURCE), "no usable source view"),
    # images
    ("image-missing", remove(f"images/{LAST:08d}.png"), "no image"),
    ("image-unreadable", write_file(f"images/{LAST:08d}.png", b"this is not a png"), "unreadable"),
    ("image-truncated", truncate(f"images/{LAST:08d}.png", 0.6), "truncated"),
    # views may differ in size (each keeps its own K, tests/pipeline/test_mixed_sizes.py); an image shrunk
    # without its K shows as a principal point outside it (the next case)
    ("image-tiny-principal-point-outside", lambda s: (resize_image(LAST, (16, 12))(s), cam_path(s))[-1],
     "principal point"),
    ("image-is-directory",
     lambda s: (image_path(s).unlink(), image_path(s).mkdir(), image_path(s))[-1], "directory"),
    # ground-truth depth PFMs (the scene's depths/)
    ("gt-pfm-bad-header", write_pfm_raw(f"depths/{LAST:08d}.pfm", b"P7\n64 48\n-1\n", BODY), "header"),
    ("gt-pfm-bad-size-line", write_pfm_raw(f"depths/{LAST:08d}.pfm", b"Pf\n64 forty\n-1\n", BODY), "size line"),
    ("gt-pfm-zero-size", write_pfm_raw(f"depths/{LAST:08d}.pfm", b"Pf\n0 48\n-1\n", b""), "positive width"),
    ("gt-pfm-bad-scale", write_pfm_raw(f"depths/{LAST:08d}.pfm", b"Pf\n64 48\nnan\n", BODY), "scale"),
    ("gt-pfm-truncated", truncate(f"depths/{LAST:08d}.pfm", 0.5), "truncated"),
    ("gt-pfm-wrong-size", write_pfm_raw(f"depths/{LAST:08d}.pfm", b"Pf\n32 24\n-1\n", BODY[: 32 * 24 * 4]),
     "depth map is 32x24"),
    ("gt-pfm-3-channels", write_pfm_raw(f"depths/{LAST:08d}.pfm", b"PF\n64 48\n-1\n", BODY * 3), "3-channel"),
]


@pytest.mark.parametrize("case, mutate, phrase", CASES, ids=[c[0] for c in CASES])
def test_depth_rejects_bad_scene_file(scene, tmp_path, capsys, case, mutate, phrase):
    bad = mutate(scene)
    out = tmp_path / "out"
    rc, _, err = run_cli(capsys, ["depth", scene, "-o", out, *FAST])
    assert_user_error(rc, err, bad, out, match=phrase)


def test_nothing_is_created_for_a_bad_scene(scene, tmp_path, capsys):
    """Validation comes before the output folder is made."""
    edit_cam(_set(6, 0, "-1"))(scene)
    out = tmp_path / "out"
    rc, _, err = run_cli(capsys, ["depth", scene, "-o", out, *FAST])
    assert_user_error(rc, err, cam_path(scene), out)
    assert not out.exists() or not any(out.rglob("*"))


# ----------------------------------------------------------------------------- options, weights, outputs


def test_weights_of_another_regularizer(scene, tmp_path, capsys):
    from rmvsnet.models import build_model
    from rmvsnet.weights import save_weights

    w = tmp_path / "wta.pt"
    save_weights(w, build_model("wta"), "wta")
    out = tmp_path / "out"
    rc, _, err = run_cli(capsys, ["depth", scene, "-o", out, "--regularizer", "gru", "--weights", w,
                                  "--no-refine", "--num-depth", "8"])
    assert_user_error(rc, err, w, out, match="'wta' regularizer")


def test_weights_not_a_torch_file(scene, tmp_path, capsys):
    w = tmp_path / "random.pt"
    w.write_bytes(np.random.default_rng(0).bytes(4096))
    out = tmp_path / "out"
    rc, _, err = run_cli(capsys, ["depth", scene, "-o", out, "--regularizer", "gru", "--weights", w, "--no-refine"])
    assert_user_error(rc, err, w, out, match="cannot read weights")


def test_weights_file_missing(scene, tmp_path, capsys):
    w = tmp_path / "nope.pt"
    out = tmp_path / "out"
    rc, _, err = run_cli(capsys, ["depth", scene, "-o", out, "--regularizer", "wta", "--weights", w, "--no-refine"])
    assert_user_error(rc, err, w, out, match="not found")


@pytest.mark.parametrize(
    "extra, phrase",
    [
        (["--scale", "0"], "--scale"),
        (["--scale", "-0.5"], "--scale"),
        (["--views", "1"], "--views"),
    ],
)
def test_bad_option_values(scene, tmp_path, capsys, extra, phrase):
    out = tmp_path / "out"
    rc, _, err = run_cli(capsys, ["depth", scene, "-o", out, *FAST, *extra])
    assert_user_error(rc, err, None, out, match=phrase)


def test_depth_planes_beyond_the_budget(scene, tmp_path, capsys):
    """A D far beyond what fits: a clear message before any compute (memory does not grow with D, but
    time does; the pipeline caps D)."""
    out = tmp_path / "out"
    rc, _, err = run_cli(capsys, ["depth", scene, "-o", out, "--regularizer", "zncc", "--no-refine",
                                  "--num-depth", "100000"])
    line = assert_user_error(rc, err, None, out, match="100000")
    assert "--num-depth" in line


def test_depth_interval_without_count_needs_num_depth(scene, tmp_path, capsys):
    """``DEPTH_MIN DEPTH_INTERVAL`` alone leaves D open: without --num-depth that is an error naming the cam."""
    bad = edit_cam(_depth_line("1.5 0.1"))(scene)
    out = tmp_path / "out"
    rc, _, err = run_cli(capsys, ["depth", scene, "-o", out, "--regularizer", "zncc", "--no-refine"])
    assert_user_error(rc, err, bad, out, match="--num-depth")


def test_argparse_usage_error_returns_2(scene, tmp_path, capsys):
    rc, _, err = run_cli(capsys, ["depth", scene, "-o", tmp_path / "o", "--num-depth", "zero"])
    assert rc == 2 and "Traceback" not in err and "--num-depth" in err
    rc, _, err = run_cli(capsys, ["no-such-command"])
    assert rc == 2 and "invalid choice" in err
    rc, out, _ = run_cli(capsys, ["depth", "--help"])
    assert rc == 0 and "--scale" in out and "--chunk" in out


@pytest.mark.parametrize("what", ["missing", "file"])
def test_scene_folder_missing_or_a_file(tmp_path, capsys, what):
    s = tmp_path / "scene"
    if what == "file":
        s.write_text("not a folder")
    rc, _, err = run_cli(capsys, ["depth", s, "-o", tmp_path / "out", *FAST])
    assert_user_error(rc, err, s, tmp_path / "out", match="not found" if what == "missing" else "is a file")


def test_output_path_is_a_file(scene, tmp_path, capsys):
    out = tmp_path / "out"
    out.write_text("I am a file")
    rc, _, err = run_cli(capsys, ["depth", scene, "-o", out, *FAST])
    assert_user_error(rc, err, out, None, match="is a file")
    assert out.read_text() == "I am a file"


def test_output_file_is_a_directory(scene, tmp_path, capsys):
    out = tmp_path / "out"
    (out / "depths" / "00000000_init.pfm").mkdir(parents=True)
    rc, _, err = run_cli(capsys, ["depth", scene, "-o", out, *FAST, "--ref", "0"])
    assert_user_error(rc, err, out / "depths" / "00000000_init.pfm", None, match="directory")
    assert [p.name for p in (out / "depths").iterdir()] == ["00000000_init.pfm"]  # no temp file left


@pytest.mark.skipif(not hasattr(os, "geteuid") or os.geteuid() == 0, reason="root ignores file permissions")
def test_output_folder_not_writable(scene, tmp_path, capsys):
    out = tmp_path / "out"
    out.mkdir()
    out.chmod(0o500)
    try:
        rc, _, err = run_cli(capsys, ["depth", scene, "-o", out, *FAST])
    finally:
        out.chmod(0o700)
    assert_user_error(rc, err, out, out)


# ----------------------------------------------------------------------------- the other commands


def _write_ply_ascii(path: Path, pts: np.ndarray) -> Path:
    head = f"ply\nformat ascii 1.0\nelement vertex {len(pts)}\nproperty float x\nproperty float y\n" \
           "property float z\nend_header\n"
    path.write_text(head + "".join(f"{x} {y} {z}\n" for x, y, z in pts))
    return path


@pytest.mark.parametrize("kind", ["missing", "empty", "non-finite", "garbage", "directory"])
def test_evaluate_bad_point_cloud(template, tmp_path, capsys, kind):
    pred = tmp_path / "pred.ply"
    if kind == "empty":
        _write_ply_ascii(pred, np.zeros((0, 3)))
    elif kind == "non-finite":
        _write_ply_ascii(pred, np.array([[0.0, 0, 1], [np.nan, 0, 1], [0, np.inf, 2]]))
    elif kind == "garbage":
        pred.write_bytes(b"ply\nformat binary_little_endian 1.0\n" + np.random.default_rng(1).bytes(300))
    elif kind == "directory":
        pred.mkdir()
    rc, out, err = run_cli(capsys, ["evaluate", pred, template / "gt.ply", "--tau", "0.04"])
    assert_user_error(rc, err, pred)
    assert "{" not in out  # no metrics printed


def test_evaluate_depths_needs_scene(template, tmp_path, capsys):
    rc, _, err = run_cli(capsys, ["evaluate", template / "gt.ply", template / "gt.ply", "--depths", tmp_path])
    assert_user_error(rc, err, None, match="--scene")


def test_evaluate_truncated_predicted_depth(template, tmp_path, capsys):
    """``evaluate --depths`` on a run folder whose PFM was cut short (e.g. copied while being written
    by a tool that does not write atomically)."""
    out = tmp_path / "out"
    assert run_cli(capsys, ["depth", template, "-o", out, *FAST, "--ref", "0", "1"])[0] == 0
    bad = out / "depths" / "00000001_init.pfm"
    bad.write_bytes(bad.read_bytes()[:100])
    rc, _, err = run_cli(capsys, ["evaluate", template / "gt.ply", template / "gt.ply", "--tau", "0.04",
                                  "--depths", out / "depths", "--scene", template])
    assert_user_error(rc, err, bad, match="truncated")


def test_reconstruct_empty_pair(scene, tmp_path, capsys):
    write_file("pair.txt", "")(scene)
    out = tmp_path / "out"
    rc, _, err = run_cli(capsys, ["reconstruct", scene, "-o", out, *FAST])
    assert_user_error(rc, err, scene / "pair.txt", out, match="empty")
    assert not (out / "fused.ply").exists()


def test_export_colmap_missing_depths(template, tmp_path, capsys):
    d = tmp_path / "no_depths"
    rc, _, err = run_cli(capsys, ["export-colmap", template, d, "-o", tmp_path / "ws"])
    assert_user_error(rc, err, d)


def test_colmap_missing_model(tmp_path, capsys):
    rc, _, err = run_cli(capsys, ["colmap", tmp_path / "sparse", tmp_path / "images", "-o", tmp_path / "scene"])
    assert_user_error(rc, err, tmp_path / "sparse")


def test_sfm_missing_images(tmp_path, capsys):
    rc, _, err = run_cli(capsys, ["sfm", tmp_path / "photos", "-o", tmp_path / "scene"])
    assert_user_error(rc, err, tmp_path / "photos", match="not found")


def test_synth_bad_size(tmp_path, capsys):
    rc, _, err = run_cli(capsys, ["synth", tmp_path / "s", "--size", "64by48"])
    assert_user_error(rc, err, None, match="--size")
    assert not (tmp_path / "s").exists()


def test_demo_bad_weights_on_existing_scene(template, tmp_path, capsys):
    """demo reuses OUT/scene when present; a bad weights file then fails before any compute."""
    shutil.copytree(template, tmp_path / "demo" / "scene")
    w = tmp_path / "w.pt"
    w.write_text("not weights")
    rc, _, err = run_cli(capsys, ["demo", "-o", tmp_path / "demo", "--weights", w, "--no-refine"])
    assert_user_error(rc, err, w, tmp_path / "demo" / "reconstruction")


def test_demo_takes_the_named_weights_that_depth_takes(template, tmp_path, capsys):
    """``rmvsnet demo --weights authors-synthetic`` runs the authors' network, as ``rmvsnet depth`` does (demo read
    only weights files before)."""
    import json

    shutil.copytree(template, tmp_path / "demo" / "scene")
    rc, out, err = run_cli(capsys, ["demo", "-o", tmp_path / "demo", "--weights", "authors-synthetic", "--no-refine",
                                    "--json"])
    assert rc == 0, err
    assert 0 < json.loads(out.strip().splitlines()[-1])["fscore"] <= 1
    records = sorted((tmp_path / "demo").rglob("*_record.json"))
    assert records and all(json.loads(r.read_text())["model"]["name"] == "authors-dtu" for r in records)


# ----------------------------------------------------------------------------- the dispatcher itself


def test_debug_shows_the_traceback(scene, tmp_path):
    write_file("pair.txt", "")(scene)
    with pytest.raises(InputError, match="pair.txt"):
        main(["--debug", "depth", str(scene), "-o", str(tmp_path / "out"), *FAST])


def test_internal_bugs_keep_their_traceback():
    with pytest.raises(ZeroDivisionError):
        _guard(lambda: 1 / 0, debug=False)
    with pytest.raises(RuntimeError, match="shape"):
        _guard(lambda: (_ for _ in ()).throw(RuntimeError("shape mismatch")), debug=False)


@pytest.mark.parametrize(
    "exc, phrase",
    [
        (PermissionError(13, "Permission denied", "/x/out.pfm"), "/x/out.pfm: permission denied"),
        (IsADirectoryError(21, "Is a directory", "/x/a.ply"), "/x/a.ply: is a directory"),
        (OSError(28, "No space left on device", "/x/b.pfm"), "/x/b.pfm: no space left on device"),
        (MemoryError(), "--scale"),
        (RuntimeError("[enforce fail at alloc_cpu.cpp:118] data. DefaultCPUAllocator: not enough memory: you "
                      "tried to allocate 123000000000 bytes."), "tried to allocate 123.0 GB"),
    ],
)
def test_environment_errors_become_one_line(capsys, exc, phrase):
    def fail():
        raise exc

    rc = _guard(fail, debug=False)
    err = capsys.readouterr().err
    assert rc == 2 and err.count("\n") == 1 and err.startswith("rmvsnet: error: ") and phrase in err


def test_ctrl_c_exits_130(capsys):
    def interrupted():
        raise KeyboardInterrupt

    assert _guard(interrupted, debug=False) == 130
    assert "re-run resumes" in capsys.readouterr().err


# ----------------------------------------------------------------------------- real processes


def test_subprocess_empty_pair_and_missing_ply(scene, tmp_path):
    """The contract checks of shared/tools/cli-contract.sh, through the installed script."""
    write_file("pair.txt", "")(scene)
    out = tmp_path / "out"
    r = run_subprocess(["depth", scene, "-o", out, "--ref", "0", "--num-depth", "16", "--regularizer", "zncc"])
    assert_user_error(r.returncode, r.stderr, scene / "pair.txt", out)
    missing = tmp_path / "missing.ply"
    r = run_subprocess(["evaluate", missing, tmp_path / "gt.ply", "--tau", "0.04"])
    assert_user_error(r.returncode, r.stderr, missing, match="not found")


@pytest.mark.skipif(sys.platform != "linux", reason="RLIMIT_AS and /proc/self/statm are Linux's")
def test_subprocess_out_of_memory(scene, tmp_path):
    """A run that cannot get its memory: one line naming the options that shrink it. The address space
    is capped after start-up so that the first big allocation of the run fails, as it would on a small
    machine."""
    out = tmp_path / "out"
    code = (
        "import resource, sys, torch, rmvsnet.cli, rmvsnet.pipeline.depth, rmvsnet.models;"
        "soft, hard = resource.getrlimit(resource.RLIMIT_AS);"
        "used = int(open('/proc/self/statm').read().split()[0]) * resource.getpagesize();"
        "resource.setrlimit(resource.RLIMIT_AS, (used + 300 * 2**20, hard));"
        "sys.exit(rmvsnet.cli.main(sys.argv[1:]))"
    )
    r = subprocess.run([sys.executable, "-c", code, "depth", str(scene), "-o", str(out), "--regularizer", "zncc",
                        "--no-refine", "--num-depth", "8", "--ref", "0", "--scale", "24", "--chunk", "8"],
                       capture_output=True, text=True, timeout=300, env=dict(os.environ, OMP_NUM_THREADS="1"))
    line = assert_user_error(r.returncode, r.stderr, None, out, match="out of memory")
    assert "--max-memory" in line and "--scale" in line and "--chunk" in line


def test_lightning_config_error_is_exit_2(tmp_path, capsys):
    """LightningCLI/jsonargparse print their usage for a bad config; the exit code is 2, the last line
    names the file and there is no traceback."""
    missing = tmp_path / "nope.yaml"
    rc, _, err = run_cli(capsys, ["fit", "--config", missing])
    assert rc == 2 and "Traceback" not in err
    last = [ln for ln in err.splitlines() if ln.strip()][-1]
    assert "error" in last and str(missing) in last


def test_error_line_is_single_line_even_for_multiline_messages(capsys):
    def fail():
        raise InputError("first\nsecond", path="a/b.txt")

    assert _guard(fail, debug=False) == 2
    err = capsys.readouterr().err
    assert err == "rmvsnet: error: a/b.txt: first second\n"


def test_outputs_of_a_failed_case_are_absent(scene, tmp_path, capsys):
    """An image that fails only when decoded fully, in the last view: nothing at all is written."""
    truncate(f"images/{LAST:08d}.png", 0.9)(scene)
    out = tmp_path / "out"
    rc, _, err = run_cli(capsys, ["depth", scene, "-o", out, *FAST])
    assert_user_error(rc, err, image_path(scene), out)
    assert output_pfms(out) == []

