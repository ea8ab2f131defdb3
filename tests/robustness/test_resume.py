"""Interrupted work: a ``rmvsnet depth`` killed at any moment leaves only complete files, and a re-run
resumes and ends with exactly the files of an uninterrupted run.

Temp files: :func:`rmvsnet.data.io.atomic_path` writes ``.{name}.{pid}-{random}{suffix}`` beside the
target and renames it; only a SIGKILL mid-write can leave one behind (an orphan), and the next write
of the same file removes it. The view being written when the kill came is incomplete (its record,
written last, is missing), so the re-run rewrites it and every orphan goes.
"""

from __future__ import annotations

import json
import os
import re
import signal
import stat
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from _robustness_corpus import (
    RMVSNET,
    cam_is_complete,
    copy_scene,
    pfm_is_complete,
    png_is_complete,
    run_cli,
    template_scene,
)

from rmvsnet.data.io import atomic_path, read_pfm, remove_orphan_temps, write_pfm

ARGS = ["--regularizer", "zncc", "--no-refine", "--num-depth", "8", "--views", "3"]
TEMP = re.compile(r"\.(?P<name>.+)\.(?P<pid>\d+)-[A-Za-z0-9_]+(?P<suffix>\.[A-Za-z0-9]+)")


@pytest.fixture(scope="module")
def template(tmp_path_factory) -> Path:
    return template_scene(tmp_path_factory)


@pytest.fixture(scope="module")
def uninterrupted(template, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("uninterrupted")
    from rmvsnet.cli import main

    assert main(["depth", str(template), "-o", str(out), *ARGS]) == 0
    return out


def listing(out: Path) -> dict[str, bytes]:
    return {str(p.relative_to(out)): p.read_bytes() for p in sorted(out.rglob("*")) if p.is_file()}


def check_complete(out: Path) -> list[Path]:
    """Every visible file is complete; returns the hidden (temp) files."""
    temps = []
    for p in sorted(out.rglob("*")):
        if not p.is_file():
            continue
        if p.name.startswith("."):
            temps.append(p)
        elif p.suffix == ".pfm":
            assert pfm_is_complete(p), p
        elif p.suffix == ".png":
            assert png_is_complete(p), p
        elif p.name.endswith("_cam.txt"):
            assert cam_is_complete(p), p
        elif p.name.endswith("_record.json"):  # the view's provenance, written last: a whole JSON object
            assert isinstance(json.loads(p.read_text()), dict), p
        else:
            raise AssertionError(f"unexpected output {p}")
    return temps


def test_sigkill_leaves_only_complete_files_and_rerun_resumes(template, uninterrupted, tmp_path, capsys):
    out = tmp_path / "out"
    exe = [str(RMVSNET)] if RMVSNET.exists() else [sys.executable, "-c",
                                                   "import sys; from rmvsnet.cli import main; sys.exit(main())"]
    env = dict(os.environ, OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")
    proc = subprocess.Popen(exe + ["depth", str(template), "-o", str(out), *ARGS], env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    first = out / "depths" / "00000000_init.pfm"
    deadline = time.monotonic() + 900  # wall clock: a loaded machine starts python slowly
    try:
        while not first.exists() and proc.poll() is None and time.monotonic() < deadline:
            time.sleep(0.002)
        proc.send_signal(signal.SIGKILL)  # mid-view 0 at the latest; a no-op if it already finished
    finally:
        proc.wait(timeout=60)
    assert first.exists(), "the run never wrote its first file"
    temps = check_complete(out)
    # at most the one write in flight when the kill came, and it is the killed process's
    assert len(temps) <= 1, temps
    for t in temps:
        m = TEMP.fullmatch(t.name)
        assert m and int(m.group("pid")) == proc.pid and (t.parent / m.group("name")).suffix == m.group("suffix")
    done = sorted(p.name for p in (out / "cams").glob("*_cam.txt")) if (out / "cams").exists() else []
    assert len(done) < 4 or proc.returncode == 0

    rc, _, _ = run_cli(capsys, ["depth", template, "-o", out, *ARGS])
    assert rc == 0
    assert check_complete(out) == []  # the orphan went with the rewrite of its file
    assert listing(out) == listing(uninterrupted)


def _dead_pid() -> int:
    p = subprocess.Popen([sys.executable, "-c", "pass"])
    p.wait()
    return p.pid


def test_rerun_removes_orphans_of_killed_writes_only(template, tmp_path, capsys):
    """An orphan from a dead writer of a file that the re-run writes is removed; a temp file of a
    running process is left alone (a concurrent run)."""
    out = tmp_path / "out"
    d = out / "depths"
    d.mkdir(parents=True)
    dead, alive = _dead_pid(), os.getppid()
    orphan = d / f".00000001_init.pfm.{dead}-abc123.pfm"
    busy = d / f".00000001_prob.pfm.{alive}-xyz789.pfm"
    orphan.write_bytes(b"Pf\n16 12\n-1\n" + bytes(10))  # half-written
    busy.write_bytes(b"Pf\n")
    rc, _, _ = run_cli(capsys, ["depth", template, "-o", out, *ARGS, "--ref", "1"])
    assert rc == 0
    assert not orphan.exists() and busy.exists()
    assert pfm_is_complete(d / "00000001_init.pfm")


def test_remove_orphan_temps_sweeps_a_folder(tmp_path):
    dead = _dead_pid()
    (tmp_path / "sub").mkdir()
    keep = [tmp_path / "a.pfm", tmp_path / ".hidden", tmp_path / f".a.pfm.{os.getpid()}-k1.pfm"]
    gone = [tmp_path / f".a.pfm.{dead}-q1.pfm", tmp_path / f".b_cam.txt.{dead}-zz.txt"]
    nested = tmp_path / "sub" / f".c.png.{dead}-p0.png"
    for p in keep + gone + [nested]:
        p.write_bytes(b"x")
    assert sorted(remove_orphan_temps(tmp_path)) == sorted(gone)
    assert all(p.exists() for p in keep) and nested.exists()
    assert remove_orphan_temps(tmp_path, recursive=True) == [nested]


def test_atomic_write_failure_leaves_old_file_and_no_temp(tmp_path):
    target = tmp_path / "d.pfm"
    write_pfm(target, np.ones((2, 3), np.float32))
    with pytest.raises(RuntimeError, match="boom"):
        with atomic_path(target) as tmp:
            tmp.write_bytes(b"Pf\n3 2\n-1\n")  # half a file, then the writer fails
            raise RuntimeError("boom")
    assert np.array_equal(read_pfm(target), np.ones((2, 3), np.float32))
    assert [p.name for p in tmp_path.iterdir()] == ["d.pfm"]


def test_atomic_write_gives_the_usual_permissions(tmp_path):
    """mkstemp makes 0o600 files; outputs must be readable like any file the user creates."""
    plain = tmp_path / "plain.txt"
    with open(plain, "w") as f:
        f.write("x")
    write_pfm(tmp_path / "d.pfm", np.zeros((2, 2), np.float32))
    assert stat.S_IMODE((tmp_path / "d.pfm").stat().st_mode) == stat.S_IMODE(plain.stat().st_mode)


def test_resume_skips_complete_views(template, uninterrupted, tmp_path, capsys):
    """A re-run does not touch a complete view: its files keep their bytes and modification times."""
    out = tmp_path / "out"
    copy_scene(uninterrupted, out)
    for p in (out / "depths").glob("00000002_*"):
        p.unlink()
    (out / "cams" / "00000002_cam.txt").unlink()
    before = {p: p.stat().st_mtime_ns for p in out.rglob("*") if p.is_file()}
    rc, _, _ = run_cli(capsys, ["depth", template, "-o", out, *ARGS])
    assert rc == 0
    assert all(p.stat().st_mtime_ns == t for p, t in before.items())
    assert listing(out) == listing(uninterrupted)
