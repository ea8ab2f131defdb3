"""``rmvsnet depth --max-memory / --tile``: the tiled sweep through the command, and the memory checks
that name the tiling option before anything is computed."""

import numpy as np
import pytest

import rmvsnet.pipeline.depth as depth_mod
from rmvsnet.cli import main
from rmvsnet.data.io import read_pfm
from rmvsnet.data.scene import Scene
from rmvsnet.data.synthetic import generate_scene
from rmvsnet.errors import InputError
from rmvsnet.inference import estimate_memory_bytes
from rmvsnet.models import build_model
from rmvsnet.models.streaming import DEFAULT_SUBPLANE
from rmvsnet.pipeline.depth import DepthOptions, estimate_view_depth
from rmvsnet.weights import load_pretrained


@pytest.fixture(scope="module")
def scene_dir(tmp_path_factory):
    root = tmp_path_factory.mktemp("tiles") / "scene"
    generate_scene(root, seed=21, num_views=4, size=(192, 128), kind="ring", num_depth=24)
    return root


def _run(capsys, argv):
    """(exit code, the stderr lines that are not progress bars)."""
    capsys.readouterr()
    rc = main([str(a) for a in argv])
    lines = capsys.readouterr().err.replace("\r", "\n").splitlines()
    return rc, "".join(ln + "\n" for ln in lines if ln.strip() and not ln.startswith("depth:"))


def test_tiled_depth_matches_one_piece(scene_dir):
    """Tiles of 64 px (6 tiles at 192×128) with the default overlap: the same winner almost everywhere."""
    scene, model = Scene.from_folder(scene_dir), load_pretrained("gru")
    one = estimate_view_depth(scene, 0, model, DepthOptions(num_views=4, num_depth=24))
    tiled = estimate_view_depth(scene, 0, model, DepthOptions(num_views=4, num_depth=24, tile=64))
    assert one.depth.shape == tiled.depth.shape == (32, 48)
    same = np.isclose(one.depth, tiled.depth, rtol=0, atol=1e-6).mean()
    assert same >= 0.99, same
    assert np.abs(one.prob - tiled.prob).max() < 0.05


def test_cli_max_memory_tiles_and_writes(scene_dir, tmp_path, capsys):
    # a budget that fits one 96-px tile but not the whole image: choose_tile splits it
    cli = {"both": True, "subplane": DEFAULT_SUBPLANE}  # the CLI's defaults: both sweeps, sub-plane depth
    need = estimate_memory_bytes(128, 192, 4, 24, **cli)
    budget = (estimate_memory_bytes(128, 192, 4, 24, tile=32, **cli) + need) / 2 / 1e9
    out = tmp_path / "out"
    rc, err = _run(capsys, ["depth", scene_dir, "-o", out, "--ref", "0", "--views", "4", "--num-depth", "24",
                            "--no-refine", "--max-memory", f"{budget:.6f}"])
    assert rc == 0, err
    d = read_pfm(out / "depths" / "00000000_init.pfm")
    assert d.shape == (32, 48) and np.isfinite(d).all() and (d > 0).all()


def test_budget_too_small_is_a_user_error(scene_dir, tmp_path, capsys):
    out = tmp_path / "out"
    rc, err = _run(capsys, ["depth", scene_dir, "-o", out, "--ref", "0", "--num-depth", "24", "--no-refine",
                            "--max-memory", "0.000001"])
    assert rc == 2 and err.count("\n") == 1 and "smallest tile" in err and "--max-memory" in err
    assert "images" in err and not list(out.rglob("*.pfm"))


def test_one_piece_beyond_available_memory_names_the_tiling_option(scene_dir, tmp_path, capsys, monkeypatch):
    """A machine with less memory than one piece needs (available memory set below the estimate): the
    run stops before computing, naming --max-memory and the reference image."""
    monkeypatch.setattr(depth_mod, "available_memory_bytes",
                        lambda device="cpu": estimate_memory_bytes(128, 192, 4, 24) // 2)
    out = tmp_path / "out"
    capsys.readouterr()
    rc = main([str(a) for a in ["depth", scene_dir, "-o", out, "--ref", "0", "--views", "4", "--num-depth", "24",
                                "--no-refine"]])
    err = capsys.readouterr().err
    # before any compute: no progress bar was drawn, one line
    assert rc == 2 and err.count("\n") == 1 and err.startswith("rmvsnet: error: ") and "--max-memory" in err, err
    assert str(scene_dir / "images") in err and not list(out.rglob("*.pfm"))
    # estimate_view_depth (the API) checks too
    with pytest.raises(InputError, match="--max-memory"):
        estimate_view_depth(Scene.from_folder(scene_dir), 0, load_pretrained("gru"),
                            DepthOptions(num_views=4, num_depth=24))


def test_tiling_needs_a_streaming_regularizer(scene_dir, tmp_path, capsys):
    rc, err = _run(capsys, ["depth", scene_dir, "-o", tmp_path / "o", "--ref", "0", "--num-depth", "24",
                            "--no-refine", "--regularizer", "zncc", "--tile", "64"])
    assert rc == 2 and "streaming regularizer" in err
    with pytest.raises(InputError, match="not cnn3d"):  # the 3D U-Net needs the whole volume
        estimate_view_depth(Scene.from_folder(scene_dir), 0, build_model("cnn3d").eval(),
                            DepthOptions(num_views=3, num_depth=8, max_memory_gb=1.0))


@pytest.mark.parametrize("value", ["0", "-1", "nan", "x"])
def test_bad_budget_values(scene_dir, tmp_path, capsys, value):
    rc, err = _run(capsys, ["depth", scene_dir, "-o", tmp_path / "o", "--max-memory", value])
    assert rc == 2 and "--max-memory" in err
