"""The memory pre-check of ``rmvsnet depth`` / ``reconstruct`` for every regularizer (#19 items 5, 11).

* :func:`rmvsnet.inference.estimate_model_memory_bytes` has an estimate for each model the CLI builds
  (gru, spatial, wta, cnn3d, cnn3d-window, zncc, authors-dtu), checked against the peak RSS measured at one small size
  (``benchmarks/memory_model.py``): 0.8 × measured ≤ estimate ≤ 3 × measured (repeated measurements differ
  by up to ~30 %); likewise ``rmvsnet synth``'s.
* A size-changing option that does not fit (``--scale``, ``--views``, ``--upsample``, ``--num-depth`` for
  cnn3d) is refused before any image is read, with one line naming the image and the option that fixes it.
* ``--chunk`` beyond D counts as D (estimate, tile choice and the suggested ``--max-memory``).
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest
from _robustness_corpus import assert_user_error, run_cli, template_scene

import rmvsnet.data.scene as scene_mod
import rmvsnet.pipeline.depth as depth_mod
from rmvsnet.inference import estimate_memory_bytes, estimate_model_memory_bytes, refinement_memory_bytes
from rmvsnet.models import build_model

REGULARIZERS = {  # CLI options selecting each model
    "gru": ["--regularizer", "gru"],
    "spatial": ["--regularizer", "spatial"],
    "wta": ["--regularizer", "wta"],
    "cnn3d": ["--regularizer", "cnn3d"],
    "cnn3d-window": ["--regularizer", "cnn3d-window"],
    "zncc": ["--regularizer", "zncc"],
    "authors-dtu": ["--weights", "authors-dtu"],
}

BENCHMARK = Path(__file__).resolve().parents[2] / "benchmarks" / "memory_model.py"


@pytest.mark.skipif(sys.platform != "linux", reason="peak RSS from /proc and ru_maxrss (Linux)")
def test_estimate_bounds_the_measured_peak():
    """Each model's estimate against its peak RSS (``benchmarks/memory_model.py --raw``: one inference per
    model, each in a fresh process; one thread, torch backend, the shipped weights): 0.8 × measured ≤
    estimate ≤ 3 × measured."""
    env = dict(os.environ, OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")
    r = subprocess.run([sys.executable, str(BENCHMARK), "--raw"], capture_output=True, text=True, timeout=900,
                       env=env)
    assert r.returncode == 0, r.stderr[-2000:]
    rows = {name: (int(m), int(e)) for name, m, e in (ln.split() for ln in r.stdout.splitlines())}
    assert set(rows) == set(REGULARIZERS)
    for name, (measured, estimate) in rows.items():
        assert measured > 30 * 2**20, f"{name}: the measured working set ({measured / 2**20:.0f} MiB) is too small"
        # repeated runs of one row measure up to ~30 % apart on this machine (docs/RESULTS.md): the estimate must
        # reach at least 0.8 of any one measurement
        assert 0.8 * measured <= estimate <= 3 * measured, \
            f"{name}: measured {measured / 2**20:.0f} MiB, estimate {estimate / 2**20:.0f} MiB"


def test_every_cli_model_has_an_estimate():
    from rmvsnet.weights import load_weights_option

    for name in REGULARIZERS:
        model = load_weights_option("gru", "authors-dtu") if name == "authors-dtu" else build_model(name)
        small, large = (estimate_model_memory_bytes(model, h, w, 3, 32) for h, w in ((256, 320), (1024, 1280)))
        assert 0 < small < large, name
    # cnn3d holds the whole volume: memory grows with D; a streaming model only adds D homographies
    cnn3d, gru = build_model("cnn3d"), build_model("gru")
    big, small = (estimate_model_memory_bytes(cnn3d, 512, 640, 3, d) for d in (256, 64))
    assert big > 3 * small
    # the sliding window holds a window of planes whatever D
    window = build_model("cnn3d-window")
    at = lambda m, d: estimate_model_memory_bytes(m, 512, 640, 3, d)  # noqa: E731
    assert at(window, 512) == at(window, 96)
    assert at(window, 256) < at(cnn3d, 256) / 2
    extra = estimate_model_memory_bytes(gru, 512, 640, 3, 256) - estimate_model_memory_bytes(gru, 512, 640, 3, 64)
    assert 192 * 9 * 8 <= extra <= 1.2 * 192 * 9 * 8  # the 192 more homographies (float64 3x3), with the margin


def test_chunk_beyond_the_planes_counts_as_the_planes():
    """#19 item 11: ``--chunk`` larger than D inflated the estimate (and the suggested --max-memory)."""
    for D in (8, 24):
        assert estimate_memory_bytes(512, 640, 3, D, chunk=4096) == estimate_memory_bytes(512, 640, 3, D, chunk=D)
        assert estimate_memory_bytes(512, 640, 3, D, chunk=D) > estimate_memory_bytes(512, 640, 3, D, chunk=1)
    from rmvsnet.inference import choose_tile

    need = estimate_memory_bytes(1200, 1600, 3, 8, chunk=8)
    assert choose_tile(1200, 1600, 3, 8, 4096, need / 1e9) is None  # the whole image fits with chunk = D


@pytest.fixture(scope="module")
def template(tmp_path_factory) -> Path:
    return template_scene(tmp_path_factory)


@pytest.fixture
def no_image_reads(monkeypatch):
    """Records every full image read of a scene (the pre-check must come before any)."""
    reads = []
    real = scene_mod.read_image

    def spy(path, *a, **kw):
        reads.append(path)
        return real(path, *a, **kw)

    monkeypatch.setattr(scene_mod, "read_image", spy)
    return reads


def _machine_with(monkeypatch, gb: float) -> None:
    """The pre-check sees ``gb`` of available memory (a small machine)."""
    monkeypatch.setattr(depth_mod, "available_memory_bytes", lambda device="cpu": int(gb * 1e9))


@pytest.mark.parametrize("name", list(REGULARIZERS))
def test_scale_typo_is_refused_before_reading(name, template, tmp_path, capsys, monkeypatch, no_image_reads):
    """``--scale 60`` on a 0.5 GB machine (64x48 → 3840x2880): one line naming the image and a --scale (or
    --max-memory for the tileable models) that fits, exit 2, no image read, nothing written."""
    _machine_with(monkeypatch, 0.5)
    out = tmp_path / "out"
    rc, _, err = run_cli(capsys, ["depth", template, "-o", out, *REGULARIZERS[name], "--no-refine", "--num-depth", "8",
                                  "--scale", "60"])
    line = assert_user_error(rc, err, template / "images", out)
    assert ("--max-memory" if name in ("gru", "spatial", "wta") else "--scale ") in line, line
    assert "GB" in line and no_image_reads == [] and not out.exists()


def test_suggested_scale_fits(template, tmp_path, capsys, monkeypatch, no_image_reads):
    """The --scale the refusal names for zncc (not tileable) passes the same check; a slightly larger one
    would not."""
    import re

    _machine_with(monkeypatch, 0.5)
    rc, _, err = run_cli(capsys, ["depth", template, "-o", tmp_path / "o", "--regularizer", "zncc", "--no-refine",
                                  "--num-depth", "8", "--scale", "60"])
    line = assert_user_error(rc, err, template / "images")
    scale = float(re.search(r"--scale (\d[\d.e-]*)", line).group(1))
    assert 1 < scale < 60 and no_image_reads == []
    model = build_model("zncc")
    est = [estimate_model_memory_bytes(model, int(48 * s) // 4 * 4, int(64 * s) // 4 * 4, 4, 8, 4)
           for s in (scale, scale * 1.25)]
    assert est[0] <= 0.9 * 0.5e9 < est[1]


def test_cnn3d_planes_are_refused(template, tmp_path, capsys, monkeypatch, no_image_reads):
    """The 3D U-Net's memory grows with D: D = 4096 at 256x192 does not fit 2 GB; the line names --num-depth."""
    _machine_with(monkeypatch, 2.0)
    rc, _, err = run_cli(capsys, ["depth", template, "-o", tmp_path / "o", "--regularizer", "cnn3d", "--no-refine",
                                  "--num-depth", "4096", "--scale", "4"])
    line = assert_user_error(rc, err, template / "images")
    assert "--num-depth" in line and no_image_reads == []


def test_upsample_that_does_not_fit_is_refused(template, tmp_path, capsys, monkeypatch, no_image_reads):
    """The refinement at ``--upsample 16`` of 1024x768 needs more than 1 GB: the line names a smaller
    --upsample that fits."""
    _machine_with(monkeypatch, 1.0)
    rc, _, err = run_cli(capsys, ["depth", template, "-o", tmp_path / "o", "--regularizer", "zncc", "--refine",
                                  "--num-depth", "8", "--scale", "16", "--upsample", "16"])
    line = assert_user_error(rc, err, template / "images", match="--upsample")
    assert "--no-refine" in line and no_image_reads == []
    up = int(line.split("pass --upsample ")[1].split()[0])
    assert 1 <= up < 16 and 4 * 3 * 768 * 1024 * 4 + refinement_memory_bytes(768, 1024, 4, up) <= 0.9e9


def test_views_that_do_not_fit_are_refused(template, tmp_path, capsys, monkeypatch, no_image_reads):
    _machine_with(monkeypatch, 0.2)
    rc, _, err = run_cli(capsys, ["depth", template, "-o", tmp_path / "o", "--regularizer", "zncc", "--no-refine",
                                  "--num-depth", "8", "--scale", "12", "--views", "4"])
    line = assert_user_error(rc, err, template / "images")
    assert "--views" in line and no_image_reads == []


def test_huge_chunk_runs_where_chunk_d_fits(template, tmp_path, capsys, monkeypatch):
    """A machine with just the memory chunk = D needs: ``--chunk 4096`` runs (the estimate clamps it)."""
    model = build_model("zncc")
    need = estimate_model_memory_bytes(model, 48, 64, 4, 8, 8)
    assert estimate_model_memory_bytes(model, 48, 64, 4, 8, 4096) == need
    _machine_with(monkeypatch, need / 0.9 / 1e9 * 1.01)
    out = tmp_path / "o"
    rc, _, err = run_cli(capsys, ["depth", template, "-o", out, "--regularizer", "zncc", "--no-refine",
                                  "--num-depth", "8", "--ref", "0", "--chunk", "4096"])
    assert rc == 0, err
    assert (out / "depths" / "00000000_init.pfm").exists()


def test_synth_size_that_cannot_render_is_refused(tmp_path, capsys):
    """``synth --size 16384x16384 --supersample 8``: 1.7e10 rays for one view need ~7 TB; refused up front."""
    out = tmp_path / "scene"
    rc, _, err = run_cli(capsys, ["synth", out, "--size", "16384x16384", "--supersample", "8"])
    line = assert_user_error(rc, err, None, match="--size")
    assert "--supersample" in line and "GB" in line and not out.exists()


RENDER = r"""
import resource, tempfile
from rmvsnet.data.synthetic import generate_scene, render_memory_bytes
rss = lambda: int(open("/proc/self/statm").read().split()[1]) * resource.getpagesize()
# the peak of this process's own memory (VmHWM): ru_maxrss would carry over the parent's peak through exec
hwm = lambda: next(int(ln.split()[1]) * 1024 for ln in open("/proc/self/status") if ln.startswith("VmHWM:"))
base = rss()
generate_scene(tempfile.mkdtemp(), seed=0, num_views=2, size=(320, 256), supersample=2, gt_points=1000)
print(hwm() - base, render_memory_bytes((320, 256), 2))
"""


@pytest.mark.skipif(sys.platform != "linux", reason="peak RSS from /proc and ru_maxrss (Linux)")
def test_render_estimate_bounds_the_measured_peak():
    env = dict(os.environ, OMP_NUM_THREADS="1")
    r = subprocess.run([sys.executable, "-c", RENDER], capture_output=True, text=True, timeout=300, env=env)
    assert r.returncode == 0, r.stderr[-2000:]
    measured, estimate = map(int, r.stdout.split()[-2:])
    assert measured <= estimate <= 3 * measured, (measured, estimate)
