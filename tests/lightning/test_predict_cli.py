"""``rmvsnet predict`` end to end: the real command over 2 DDP processes (gloo, CPU) writes every
view exactly once, with the depth maps of ``rmvsnet depth --no-refine``; a re-run resumes; a bad
scene is one error line and exit code 2."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from rmvsnet.cli import main
from rmvsnet.lightning.predict import DepthPredictionWriter
from rmvsnet.pipeline.depth import read_view_depth, view_outputs

NUM_VIEWS = 5
CONFIG = Path(__file__).parents[2] / "rmvsnet" / "configs" / "predict.yaml"


def _rmvsnet_command() -> list[str]:
    # the console script, not `python -c`: DDP starts its other processes by re-running sys.argv
    script = Path(sys.executable).with_name("rmvsnet")
    if not script.exists():
        found = shutil.which("rmvsnet")
        if found is None:
            pytest.skip("the rmvsnet console script is not installed")
        script = Path(found)
    return [sys.executable, str(script)]


@pytest.fixture(scope="module")
def scene(tmp_path_factory) -> Path:
    from rmvsnet.data.synthetic import generate_scene  # open3d: slow to import, only these tests need it

    root = tmp_path_factory.mktemp("predict_cli") / "ring"
    generate_scene(root, seed=3, num_views=NUM_VIEWS, size=(64, 48), kind="ring", num_depth=16)
    return root


def _predict_args(scene: Path, out: Path, *extra: str) -> list[str]:
    return ["predict", "--config", str(CONFIG), "--data.predict_scene", str(scene), "--data.predict_out", str(out),
            "--trainer.enable_progress_bar", "false", *extra]


def _rank_logs(out: Path, world: int) -> list[list[int]]:
    """Views each rank wrote, from the writer's ``rank view`` lines (checked to name their own rank)."""
    writer = DepthPredictionWriter(out)
    per_rank = []
    for r in range(world):
        fields = writer.log_path(r).read_text().split()
        ranks, views = [int(k) for k in fields[::2]], [int(v) for v in fields[1::2]]
        assert ranks == [r] * len(views)
        per_rank.append(views)
    return per_rank


@pytest.mark.slow
def test_ddp_predict_writes_each_view_once_with_the_depth_commands_maps(scene, tmp_path):
    out = tmp_path / "out"
    env = dict(os.environ, OMP_NUM_THREADS="1", PYTHONWARNINGS="ignore")
    proc = subprocess.run(
        _rmvsnet_command() + _predict_args(scene, out, "--trainer.devices", "2", "--trainer.strategy", "ddp",
                                           "--trainer.accelerator", "cpu"),
        capture_output=True, text=True, timeout=300, env=env, cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr[-3000:]

    per_rank = _rank_logs(out, 2)
    assert all(per_rank)  # both processes worked
    assert sorted(per_rank[0] + per_rank[1]) == list(range(NUM_VIEWS))  # every view by exactly one rank
    for v in range(NUM_VIEWS):
        pngs = [out / "depths" / f"{v:08d}_{kind}.png" for kind in ("init", "prob")]
        for p in view_outputs(out, v, False) + pngs:
            assert p.is_file(), p
    assert not [p for p in out.rglob(".*") if p.is_file()]  # no temp file left behind
    assert (out / "logs" / "predict_config.yaml").is_file() and not (tmp_path / "config.yaml").exists()

    # the same maps as `rmvsnet depth --no-refine` (the same shipped weights, D from the cam files)
    ref = tmp_path / "ref"
    assert main(["depth", str(scene), "-o", str(ref), "--no-refine"]) == 0
    for v in range(NUM_VIEWS):
        got, want = read_view_depth(out, v), read_view_depth(ref, v)
        assert got.depth.shape == (12, 16) and got.num_depth == want.num_depth == 16
        np.testing.assert_allclose(got.depth, want.depth, rtol=1e-5)
        np.testing.assert_allclose(got.prob, want.prob, atol=1e-5)
        np.testing.assert_allclose(got.K, want.K, rtol=1e-5)  # the depth command scales K in float32
        np.testing.assert_array_equal(got.E, want.E)
        assert (got.depth_min, got.depth_max) == pytest.approx((want.depth_min, want.depth_max))

    # a re-run finds every view complete: nothing is written again
    stamps = {p: p.stat().st_mtime_ns for p in (out / "depths").iterdir()}
    assert main(_predict_args(scene, out, "--trainer.devices", "1")) == 0
    assert _rank_logs(out, 1) == [[]]
    assert {p: p.stat().st_mtime_ns for p in (out / "depths").iterdir()} == stamps


def test_missing_scene_is_one_error_line_and_exit_code_2(tmp_path, capsys):
    missing, out = tmp_path / "no_such_scene", tmp_path / "out"
    assert main(_predict_args(missing, out)) == 2
    errors = [line for line in capsys.readouterr().err.splitlines() if line.startswith("rmvsnet: error:")]
    assert len(errors) == 1 and str(missing) in errors[0] and "scene folder not found" in errors[0]
    assert not out.exists()  # failed before creating anything


def test_predict_without_a_scene_says_which_options_to_pass(tmp_path, capsys):
    assert main(["predict", "--config", str(CONFIG), "--trainer.enable_progress_bar", "false"]) == 2
    err = capsys.readouterr().err
    assert "--data.predict_scene" in err and "--data.predict_out" in err
