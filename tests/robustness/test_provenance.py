"""Resume trusts only what it made: each view's ``depths/{v:08d}_record.json`` says what produced its maps
(scene, image and cam hashes, model and weights hash, options), and a re-run reuses a view only when all of
it matches and every map still has its recorded hash. Anything else is recomputed with one line on stderr
saying why; a folder holding another scene's maps is refused (exit 2) before anything is written.
"""

from __future__ import annotations

import hashlib
import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from _robustness_corpus import FAST, PROGRESS_BAR, assert_user_error, copy_scene, run_cli, template_scene
from PIL import Image

from rmvsnet.data.io import read_cam

ARGS = [*FAST, "--views", "3"]
VIEWS = [0, 1, 2, 3]


@pytest.fixture(scope="module")
def template(tmp_path_factory) -> Path:
    return template_scene(tmp_path_factory)


@pytest.fixture(scope="module")
def first_run(template, tmp_path_factory) -> Path:
    """Depth of every view of the template, D=8: the folder the cases copy."""
    from rmvsnet.cli import main

    out = tmp_path_factory.mktemp("provenance") / "out"
    assert main(["depth", str(template), "-o", str(out), *ARGS]) == 0
    return out


@pytest.fixture
def out(first_run, tmp_path) -> Path:
    dst = tmp_path / "out"
    shutil.copytree(first_run, dst)
    return dst


def stamps(out: Path) -> dict[str, int]:
    return {str(p.relative_to(out)): p.stat().st_mtime_ns for p in sorted(out.rglob("*")) if p.is_file()}


def notices(err: str) -> list[str]:
    lines = [ln for ln in err.replace("\r", "\n").splitlines() if ln.strip() and not PROGRESS_BAR.match(ln)]
    assert all(ln.startswith("rmvsnet: warning: ") for ln in lines), lines
    return [ln[len("rmvsnet: warning: "):] for ln in lines]


def record(out: Path, v: int) -> dict:
    return json.loads((out / "depths" / f"{v:08d}_record.json").read_text())


def test_record_names_the_inputs_and_the_outputs_by_hash(template, first_run):
    """Checked with hashlib on the files themselves, not with rmvsnet's own digest."""
    sha = lambda p: hashlib.sha256(Path(p).read_bytes()).hexdigest()  # noqa: E731
    from rmvsnet.data.io import read_pair

    pair = {v: [v] + [s for s, _ in srcs][:2] for v, srcs in read_pair(template / "pair.txt").items()}
    for v in VIEWS:
        rec = record(first_run, v)
        assert [i["view"] for i in rec["inputs"]] == pair[v]
        for i in rec["inputs"]:
            assert i["image"] == sha(template / "images" / f"{i['view']:08d}.png")
            assert i["cam"] == sha(template / "cams" / f"{i['view']:08d}_cam.txt")
        assert rec["options"]["num_depth"] == 8 and rec["options"]["refine"] is False
        assert rec["model"]["name"] == "ZNCCSweep" and len(rec["model"]["weights"]) == 64
        files = sorted(str(p.relative_to(first_run)) for p in first_run.rglob(f"{v:08d}_*")
                       if not p.name.endswith("_record.json"))
        assert sorted(rec["outputs"]) == files
        assert all(rec["outputs"][f] == sha(first_run / f) for f in files)
        assert rec["result"]["num_depth"] == 8


def test_same_run_reuses_everything_silently(template, out, capsys):
    before = stamps(out)
    rc, _, err = run_cli(capsys, ["depth", template, "-o", out, *ARGS])
    assert rc == 0 and notices(err) == []
    assert stamps(out) == before


def test_a_moved_copy_of_the_scene_is_the_same_scene(template, out, tmp_path, capsys):
    moved = copy_scene(template, tmp_path / "moved")
    before = stamps(out)
    rc, _, err = run_cli(capsys, ["depth", moved, "-o", out, *ARGS])
    assert rc == 0 and notices(err) == []
    assert stamps(out) == before


def test_other_num_depth_is_recomputed_and_said(template, out, capsys):
    rc, _, err = run_cli(capsys, ["depth", template, "-o", out, *FAST, "--views", "3", "--num-depth", "12"])
    assert rc == 0
    assert notices(err) == ["views 0, 1, 2, 3: recomputing: its maps were made with num_depth 8 -> 12"]
    for v in VIEWS:
        assert record(out, v)["options"]["num_depth"] == 12
        assert read_cam(out / "cams" / f"{v:08d}_cam.txt").depth_num == 12


def test_reconstruct_never_fuses_maps_of_other_options(template, out, capsys):
    """Maps made with D=8 and no refinement; reconstruct with D=12: every view it fuses is recomputed."""
    rc, _, err = run_cli(capsys, ["reconstruct", template, "-o", out, *FAST, "--views", "3", "--num-depth", "12",
                                  "--min-consistent", "1"])
    assert rc == 0, err
    assert any(n.startswith("views 0, 1, 2, 3: recomputing:") and "num_depth 8 -> 12" in n for n in notices(err))
    assert {record(out, v)["options"]["num_depth"] for v in VIEWS} == {12}


def test_other_model_is_recomputed(template, out, capsys):
    rc, _, err = run_cli(capsys, ["depth", template, "-o", out, "--regularizer", "wta", "--no-refine",
                                  "--num-depth", "8", "--views", "3", "--ref", "1"])
    assert rc == 0, err
    assert notices(err) == ["view 1: recomputing: its maps were made with model ZNCCSweep -> wta"]
    assert record(out, 1)["model"]["name"] == "wta"


def test_changed_image_recomputes_the_views_that_use_it(template, out, tmp_path, capsys):
    scene = copy_scene(template, tmp_path / "edited")
    img = scene / "images" / "00000003.png"
    a = np.asarray(Image.open(img)).copy()
    a[:8] = 255 - a[:8]
    Image.fromarray(a).save(img)
    users = [v for v in VIEWS if 3 in [i["view"] for i in record(out, v)["inputs"]]]
    assert 0 < len(users) < len(VIEWS)  # the case needs views that use view 3 and views that do not
    before = stamps(out)
    rc, _, err = run_cli(capsys, ["depth", scene, "-o", out, *ARGS])
    assert rc == 0
    assert notices(err) == [f"view{'s' if len(users) > 1 else ''} {', '.join(map(str, users))}: recomputing: "
                            "its maps were made with view 3's image changed"]
    after = stamps(out)
    for v in VIEWS:
        changed = after[f"depths/{v:08d}_record.json"] != before[f"depths/{v:08d}_record.json"]
        assert changed == (v in users), v


def test_a_map_replaced_after_its_record_is_not_trusted(template, out, capsys):
    """A map copied in from elsewhere (here: view 0's prob over view 2's) does not match the record."""
    shutil.copyfile(out / "depths" / "00000000_prob.pfm", out / "depths" / "00000002_prob.pfm")
    rc, _, err = run_cli(capsys, ["depth", template, "-o", out, *ARGS])
    assert rc == 0
    assert notices(err) == ["view 2: recomputing: depths/00000002_prob.pfm changed after it was written"]
    rec = record(out, 2)
    assert rec["outputs"]["depths/00000002_prob.pfm"] == hashlib.sha256(
        (out / "depths" / "00000002_prob.pfm").read_bytes()).hexdigest()


def test_maps_without_records_are_recomputed(template, out, capsys):
    for v in VIEWS:
        (out / "depths" / f"{v:08d}_record.json").unlink()
    rc, _, err = run_cli(capsys, ["depth", template, "-o", out, *ARGS])
    assert rc == 0
    (line,) = notices(err)
    assert line.startswith("views 0, 1, 2, 3: recomputing:") and "no record" in line
    assert all((out / "depths" / f"{v:08d}_record.json").exists() for v in VIEWS)


def test_output_folder_of_another_scene_is_refused(out, tmp_path, capsys):
    """Another scene folder with no image in common: recomputing would overwrite that scene's maps."""
    from rmvsnet.data.synthetic import generate_scene

    other = generate_scene(tmp_path / "other", seed=5, num_views=4, size=(64, 48), kind="ring", num_depth=16)
    before = {k: (out / k).read_bytes() for k in stamps(out)}
    rc, _, err = run_cli(capsys, ["depth", other, "-o", out, *ARGS])
    assert_user_error(rc, err, out, match="another scene")
    assert {k: (out / k).read_bytes() for k in stamps(out)} == before


def test_weights_for_the_zncc_sweep_are_an_error(template, tmp_path, capsys):
    """The ZNCC sweep has no weights: a --weights given with it was silently ignored."""
    from rmvsnet.weights import shipped_path

    weights = shipped_path("gru")
    rc, _, err = run_cli(capsys, ["depth", template, "-o", tmp_path / "o", *ARGS, "--weights", weights])
    assert_user_error(rc, err, weights, out=tmp_path / "o", match="no weights")


def test_depth_range_that_misses_the_scene_is_warned(template, tmp_path, capsys):
    """Every cam's range moved far behind the surface: the last plane wins nearly everywhere."""
    scene = copy_scene(template, tmp_path / "far")
    ranges = {}
    for v in VIEWS:
        p = scene / "cams" / f"{v:08d}_cam.txt"
        lines = p.read_text().splitlines()
        cam = read_cam(p)
        lo = 3 * cam.depth_max  # far enough to miss the surface, near enough for parallax (>= 1 px)
        lines[-1] = f"{lo} {lo / 10} 8 {2 * lo}"
        p.write_text("\n".join(lines) + "\n")
        ranges[v] = (lo, 2 * lo)
    rc, _, err = run_cli(capsys, ["depth", scene, "-o", tmp_path / "o", *ARGS])
    assert rc == 0
    (line,) = notices(err)
    assert line.startswith("the depth range seems to miss the scene in 4 of 4 views"), line
    assert f"view 0 [{ranges[0][0]:g}, {ranges[0][1]:g}]" in line
    # the template's own ranges hold the surface: no warning (the first run above said nothing either)
    rc, _, err = run_cli(capsys, ["depth", template, "-o", tmp_path / "o2", *ARGS, "--ref", "0"])
    assert rc == 0 and notices(err) == []
