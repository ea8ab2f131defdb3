"""No input is ever modified: an output folder that is the scene, a parent of it, a folder inside its
layout, or one whose ``cams/`` / ``depths/`` lead (through symlinks) onto the scene's files is refused
with exit code 2 and one line naming it, before anything is read or written. ``-o SCENE/sub`` is fine.
"""

from __future__ import annotations

import os
from pathlib import Path

import pytest
from _robustness_corpus import FAST, assert_user_error, copy_scene, run_cli, template_scene

from rmvsnet.data.outputs import check_output_folder
from rmvsnet.data.scene import Scene
from rmvsnet.errors import InputError
from rmvsnet.pipeline.depth import DepthOptions, run_depth


@pytest.fixture(scope="module")
def template(tmp_path_factory) -> Path:
    return template_scene(tmp_path_factory)


@pytest.fixture
def scene(template, tmp_path) -> Path:
    return copy_scene(template, tmp_path / "scene")


def snapshot(folder: Path) -> dict[str, tuple[bytes, int]]:
    """Every entry below ``folder`` (files with their bytes and mtimes, folders and links by name)."""
    return {str(p.relative_to(folder)): (p.read_bytes(), p.stat().st_mtime_ns) if p.is_file() and not p.is_symlink()
            else (b"", 0) for p in sorted(folder.rglob("*"))}


def _same(s: Path) -> Path:
    return s


def _parent(s: Path) -> Path:
    return s.parent


def _dotdot(s: Path) -> Path:
    return s / "images" / ".." / ".." / s.name


def _cams(s: Path) -> Path:
    return s / "cams"


def _inside_images(s: Path) -> Path:
    return s / "images" / "out"


def _symlink_to_scene(s: Path) -> Path:
    link = s.parent / "link"
    link.symlink_to(s, target_is_directory=True)
    return link


def _cams_symlinked_into_scene(s: Path) -> Path:
    out = s.parent / "out"
    out.mkdir()
    (out / "cams").symlink_to(s / "cams", target_is_directory=True)
    return out


def _depths_symlinked_onto_gt(s: Path) -> Path:
    out = s.parent / "out2"
    out.mkdir()
    (out / "depths").symlink_to(s / "depths", target_is_directory=True)
    return out


CASES = {"same": _same, "parent": _parent, "dotdot": _dotdot, "cams": _cams, "inside_images": _inside_images,
         "symlink_to_scene": _symlink_to_scene, "cams_symlink": _cams_symlinked_into_scene,
         "depths_symlink": _depths_symlinked_onto_gt}


@pytest.mark.parametrize("command", ["depth", "reconstruct"])
@pytest.mark.parametrize("case", sorted(CASES))
def test_output_over_the_scene_is_refused(scene, case, command, capsys):
    out = CASES[case](scene)
    before = snapshot(scene.parent)
    rc, _, err = run_cli(capsys, [command, scene, "-o", out, *FAST, "--views", "3"])
    line = assert_user_error(rc, err, out, match="never writes over its inputs")
    assert snapshot(scene.parent) == before, line  # nothing written, not even an empty folder


def test_scene_given_through_a_symlink_is_still_protected(scene, capsys):
    """``rmvsnet depth LINK -o SCENE`` where LINK points at SCENE: the same folder once resolved."""
    link = _symlink_to_scene(scene)
    before = snapshot(scene)
    rc, _, err = run_cli(capsys, ["depth", link, "-o", scene, *FAST])
    assert_user_error(rc, err, scene, match="input scene folder")
    assert snapshot(scene) == before


def test_a_sub_folder_of_the_scene_is_fine(scene, capsys):
    before = snapshot(scene)
    out = scene / "rmvsnet"
    rc, _, err = run_cli(capsys, ["depth", scene, "-o", out, *FAST, "--views", "3", "--ref", "0"])
    assert rc == 0, err
    assert (out / "depths" / "00000000_init.pfm").is_file()
    assert {k: v for k, v in snapshot(scene).items() if not k.startswith("rmvsnet")} == before


def test_the_pipeline_refuses_too(scene):
    """The check lives in the pipeline (``run_depth``), not only in the CLI: an API call is refused as well."""
    from rmvsnet.models import build_model

    s = Scene.from_folder(scene)
    before = snapshot(scene)
    with pytest.raises(InputError, match="never writes over its inputs") as e:
        run_depth(s, scene, [0], build_model("zncc"), DepthOptions(num_views=3, num_depth=8), progress=False)
    assert e.value.path == os.fspath(scene)
    assert snapshot(scene) == before


def test_photos_folder_inside_the_output_is_refused(tmp_path, capsys):
    """``rmvsnet reconstruct PHOTOS -o OUT`` with the photos in ``OUT/images``: OUT would turn into a scene
    holding the photos (and a re-run would read it as one)."""
    from PIL import Image

    photos = tmp_path / "trip" / "images"
    photos.mkdir(parents=True)
    for i in range(3):
        Image.new("RGB", (32, 24), (40 * i, 80, 120)).save(photos / f"p{i}.png")
    before = snapshot(tmp_path)
    rc, _, err = run_cli(capsys, ["reconstruct", tmp_path / "trip", "-o", tmp_path / "trip", *FAST])
    assert_user_error(rc, err, tmp_path / "trip", match="contains the input")
    assert snapshot(tmp_path) == before


@pytest.mark.parametrize(("out", "ok"), [("a/b", False), ("a", False), ("a/b/c", True), ("x", True),
                                         ("a/b/cams", False), ("a/b/cams/z", False), ("a/b2", True)])
def test_check_output_folder_rules(tmp_path, out, ok):
    """The rules on paths alone: the scene a/b (with cams/) may hold outputs in a sub-folder, never be,
    contain or hold them in its layout."""
    from rmvsnet.data.outputs import scene_inputs

    (tmp_path / "a" / "b" / "cams").mkdir(parents=True)
    roots, inputs = scene_inputs(tmp_path / "a" / "b")
    if ok:
        check_output_folder(tmp_path / out, roots, inputs, ("depths", "cams"))
    else:
        with pytest.raises(InputError, match="never writes over its inputs"):
            check_output_folder(tmp_path / out, roots, inputs, ("depths", "cams"))


def test_scene_conversions_never_write_over_their_inputs(tmp_path, capsys):
    """``colmap`` / ``sfm`` / ``export-colmap`` are refused before they read anything: the usual COLMAP
    project has ``PROJECT/images``, and ``-o PROJECT`` would write the scene's images among the user's."""
    project = tmp_path / "project"
    (project / "images").mkdir(parents=True)
    (project / "sparse").mkdir()
    (project / "images" / "a.jpg").write_bytes(b"not read")
    before = snapshot(tmp_path)
    for argv in (["colmap", project / "sparse", project / "images", "-o", project],
                 ["colmap", project / "sparse", project / "images", "-o", project / "images"],
                 ["sfm", project / "images", "-o", project],
                 ["sfm", project / "images", "-o", tmp_path / "new", "--work-dir", project / "images" / "w"],
                 ["export-colmap", project, project / "depths", "-o", project]):
        rc, _, err = run_cli(capsys, argv)
        assert_user_error(rc, err, argv[argv.index("--work-dir") + 1] if "--work-dir" in argv else argv[-1],
                          match="never writes over its inputs")
        assert snapshot(tmp_path) == before, argv
