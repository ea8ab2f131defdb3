"""Shared pieces of the robustness tests: one small generated scene per session, copied per case,
and the checks every bad-input case makes (exit code 2, one line naming the file, no traceback,
nothing written).

Not a conftest.py on purpose: several test folders have one and share the module name ``conftest``.
"""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np

from rmvsnet.cli import main

REPO = Path(__file__).resolve().parents[2]
RMVSNET = REPO / ".venv" / "bin" / "rmvsnet"
SCENE_ARGS = {"seed": 0, "num_views": 4, "size": (64, 48), "kind": "ring", "num_depth": 16}
PROGRESS_BAR = re.compile(r"^[\w -]+:\s+\d+%\|")  # tqdm: "depth:   0%|          | 0/4 [...]"
#: the fast depth run every case uses (no weights needed)
FAST = ["--regularizer", "zncc", "--no-refine", "--num-depth", "8"]


def template_scene(tmp_path_factory) -> Path:
    """The generated scene, made once per test session (shared by every module via the base temp dir).

    Treat it as read-only; copy it with :func:`copy_scene` before changing anything.
    """
    root = tmp_path_factory.getbasetemp() / "robustness_template"
    if not (root / "pair.txt").exists():  # pair.txt is written last
        from rmvsnet.data.synthetic import generate_scene

        generate_scene(root, **SCENE_ARGS)
    return root


def copy_scene(template: Path, dst: Path) -> Path:
    shutil.copytree(template, dst)
    return dst


def run_cli(capsys, argv: list[str]) -> tuple[int, str, str]:
    """``rmvsnet.cli.main(argv)`` in-process: (exit code, stdout, stderr)."""
    capsys.readouterr()
    rc = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return rc, out, err


def run_subprocess(argv: list[str], timeout: float = 300) -> subprocess.CompletedProcess:
    """The installed ``rmvsnet`` script (real exit code and stderr)."""
    launcher = [sys.executable, "-c", "import sys; from rmvsnet.cli import main; sys.exit(main())"]
    exe = [str(RMVSNET)] if RMVSNET.exists() else launcher
    env = dict(os.environ, OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")
    return subprocess.run(exe + [str(a) for a in argv], capture_output=True, text=True, timeout=timeout, env=env)


def output_pfms(out: Path) -> list[Path]:
    """What ``find OUT -name '*.pfm'`` lists."""
    return sorted(Path(out).rglob("*.pfm")) if Path(out).exists() else []


def assert_user_error(rc: int, err: str, names: str | Path | None, out: Path | None = None,
                      match: str | None = None) -> str:
    """The contract for a bad input: exit code 2, exactly one stderr line
    ``rmvsnet: error: <file>: <message>`` that names the file (nothing else on stderr but progress
    bars drawn before the failure), no traceback, no output PFM.

    Returns:
        the error line.
    """
    lines = [ln for ln in err.replace("\r", "\n").splitlines() if ln.strip()]
    # a failure during the per-view loop comes after tqdm drew its bar: bars may precede the line
    other = [ln for ln in lines if not PROGRESS_BAR.match(ln)]
    assert rc == 2, f"exit code {rc}, stderr: {err[-2000:]}"
    assert "Traceback" not in err, err
    assert len(other) == 1 and other[0].startswith("rmvsnet: error: "), \
        f"expected one error line and nothing else but progress bars, got: {lines}"
    line = other[0]
    if names is not None:
        assert str(names) in line, f"{names!s} not named in {line!r}"
    if match is not None:
        assert match.lower() in line.lower(), f"{match!r} not in {line!r}"
    if out is not None:
        assert output_pfms(out) == [], f"outputs were written: {output_pfms(out)}"
    return line


def pfm_is_complete(path: Path) -> bool:
    """An independent PFM check (header, size line, scale, enough data) that does not use rmvsnet."""
    raw = Path(path).read_bytes()
    parts = raw.split(b"\n", 3)
    if len(parts) < 4 or parts[0] not in (b"Pf", b"PF"):
        return False
    try:
        w, h = map(int, parts[1].split())
        scale = float(parts[2])
    except ValueError:
        return False
    c = 3 if parts[0] == b"PF" else 1
    data = parts[3]
    if scale == 0 or len(data) != w * h * c * 4:
        return False
    return bool(np.isfinite(np.frombuffer(data, dtype="<f4" if scale < 0 else ">f4")).all())


def png_is_complete(path: Path) -> bool:
    """A PNG ends with its IEND chunk; a half-written one does not. PIL must also decode it fully."""
    from PIL import Image

    raw = Path(path).read_bytes()
    if not (raw.startswith(b"\x89PNG\r\n\x1a\n") and raw.endswith(b"IEND\xaeB`\x82")):
        return False
    with Image.open(path) as im:
        im.load()
    return True


def cam_is_complete(path: Path) -> bool:
    """extrinsic 4x4, intrinsic 3x3 and a depth line of 4 numbers (what ``rmvsnet depth`` writes)."""
    lines = [ln.split() for ln in Path(path).read_text().splitlines() if ln.strip()]
    if len(lines) != 10 or lines[0] != ["extrinsic"] or lines[5] != ["intrinsic"]:
        return False
    try:
        rows = [[float(t) for t in r] for r in lines[1:5] + lines[6:9]]
        depth = [float(t) for t in lines[9]]
    except ValueError:
        return False
    return all(len(r) == 4 for r in rows[:4]) and all(len(r) == 3 for r in rows[4:]) and len(depth) == 4
