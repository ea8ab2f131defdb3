"""Every numeric option of every subcommand has a checked range, and the option fuzz.

* The parser walk: each option of each ``rmvsnet`` subcommand (argparse actions) that takes a number has a
  :class:`~rmvsnet.cli._common.NumberRange` type (a new option with ``type=int``/``float`` or an unchecked
  default fails here), shows its range in ``--help``, and accepts exactly the edge values its range holds.
* The fuzz: for each command and numeric option, nan, inf, -inf, 0, -1, 1e30, 1e-30 (and 1.5 for integers)
  end either with exit 2 and one line naming the option (or the file), never a traceback, or with exit 0
  and a complete output; in-process (``rmvsnet.cli.main``), a few through the installed script.
"""

from __future__ import annotations

import argparse
import math
import shutil
from pathlib import Path

import numpy as np
import pytest
from _robustness_corpus import FAST, assert_user_error, output_pfms, run_cli, run_subprocess, template_scene

from rmvsnet.cli import LIGHTNING_COMMANDS, build_parser
from rmvsnet.cli._common import MAX_NUM_DEPTH, NumberList, NumberRange

EDGES = ["nan", "inf", "-inf", "0", "-1", "1e30", "1e-30", "1.5", "-0", "NaN", "1e999"]


def subparsers() -> dict[str, argparse.ArgumentParser]:
    parser, _ = build_parser()
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    return {name: p for name, p in sub.choices.items() if name not in LIGHTNING_COMMANDS}


def numeric_options() -> list[tuple[str, str, argparse.Action]]:
    """(command, option, action) for every option whose values are numbers."""
    found = []
    for cmd, p in subparsers().items():
        for a in p._actions:
            if not a.option_strings or a.nargs == 0:
                continue
            t = a.type
            if isinstance(t, NumberRange | NumberList):
                found.append((cmd, a.option_strings[-1], a))
    return found


def required_argv(cmd: str, p: argparse.ArgumentParser) -> list[str]:
    """Placeholder values for the positionals and required options of a subcommand."""
    argv = [cmd]
    for a in p._actions:
        if not a.option_strings and a.nargs not in ("?", "*") and a.dest != "help":
            argv.append("x")
        elif a.option_strings and a.required:
            argv += [a.option_strings[-1], "x"]
    return argv


def expected_ok(text: str, rng: NumberRange) -> bool:
    """Whether ``text`` lies in the range, computed here from the stated bounds."""
    v = float(text)
    if not math.isfinite(v):
        return False
    if rng.integer and not text.lstrip("-").isdigit():
        return False
    if rng.lo is not None and not (v > rng.lo or (v == rng.lo and not rng.lo_open)):
        return False
    return rng.hi is None or v < rng.hi or (v == rng.hi and not rng.hi_open)


def test_every_numeric_option_has_a_range():
    """An option typed int/float, with a custom type, or with a numeric default but no range type fails."""
    unchecked = []
    for cmd, p in subparsers().items():
        for a in p._actions:
            if not a.option_strings or a.nargs == 0 or isinstance(a, argparse._HelpAction):
                continue
            numeric_default = isinstance(a.default, int | float) and not isinstance(a.default, bool)
            typed = a.type is not None
            if (typed or numeric_default) and not isinstance(a.type, NumberRange | NumberList):
                unchecked.append(f"{cmd} {a.option_strings[-1]} (type {a.type!r}, default {a.default!r})")
    assert not unchecked, f"numeric options without a range: {unchecked}"
    names = {(c, o) for c, o, _ in numeric_options()}
    assert {("depth", "--scale"), ("reconstruct", "--prob-thresh"), ("evaluate", "--downsample"),
            ("synth", "--views"), ("sfm", "--seed")} <= names


def test_ranges_show_in_help(capsys):
    for cmd, opt, a in numeric_options():
        p = subparsers()[cmd]
        text = " ".join(p.format_help().split())
        rng = a.type.describe()
        assert f"range: {rng}" in text, (cmd, opt, rng)
    text = " ".join(subparsers()["reconstruct"].format_help().split())
    assert "photometric filter: min probability" in text and "range: [0, 1))" in text
    assert "(range: integers 2..1024; default: 5)" in " ".join(subparsers()["depth"].format_help().split())


@pytest.mark.parametrize("cmd, opt, action", numeric_options(), ids=lambda x: x if isinstance(x, str) else "")
def test_numeric_option_accepts_exactly_its_range(cmd, opt, action, capsys):
    """Parsing alone: every edge value is accepted iff the stated range holds it; a refusal is one line on
    stderr naming the option and its range, exit code 2."""
    p = subparsers()[cmd]
    rng = action.type.element if isinstance(action.type, NumberList) else action.type
    base = required_argv(cmd, p)
    for text in EDGES:
        capsys.readouterr()
        try:
            ns = p.parse_args(base[1:] + [f"{opt}={text}"])
            rc = 0
        except SystemExit as e:
            rc = e.code
        err = capsys.readouterr().err
        if expected_ok(text, rng):
            assert rc == 0, (cmd, opt, text, err)
            got = getattr(ns, action.dest)
            got = got[0] if isinstance(got, tuple | list) else got
            assert math.isfinite(got) and got == float(text)
        else:
            lines = [ln for ln in err.splitlines() if ln.strip()]
            assert rc == 2 and len(lines) == 1, (cmd, opt, text, err)
            bounds = rng.describe().removeprefix("integers").strip()  # "expected an integer 2..4096"
            assert lines[0].startswith("rmvsnet: error: ") and opt in lines[0] and bounds in lines[0], lines[0]


def test_range_bounds_are_the_pipeline_limits():
    from rmvsnet.cli.reconstruct import MAX_SOURCES
    from rmvsnet.pipeline.depth import DepthOptions
    from rmvsnet.pipeline.reconstruct import ReconstructOptions

    assert MAX_NUM_DEPTH == DepthOptions().max_num_depth
    assert MAX_SOURCES == ReconstructOptions().max_sources


# ----------------------------------------------------------------------------- the fuzz, in-process


@pytest.fixture(scope="module")
def template(tmp_path_factory) -> Path:
    return template_scene(tmp_path_factory)


@pytest.fixture(scope="module")
def depth_run(template, tmp_path_factory) -> Path:
    """One complete depth run of the template (zncc, no refinement): reconstruct and export-colmap reuse it."""
    from rmvsnet.cli import main

    out = tmp_path_factory.mktemp("opts") / "run"
    assert main(["depth", str(template), "-o", str(out), *FAST]) == 0
    return out


def _fused_points(ply: Path) -> int:
    from rmvsnet.pipeline.pointcloud import read_ply

    return len(read_ply(ply)[0])


def _base(cmd: str, template: Path, depth_run: Path, out: Path) -> tuple[list[str], callable]:
    """A working command line of ``cmd`` on small generated inputs and a check that its output is complete."""
    if cmd == "depth":
        return ["depth", template, "-o", out, "--ref", "0", *FAST], lambda: len(output_pfms(out)) == 2
    if cmd == "reconstruct":
        shutil.copytree(depth_run, out)  # the maps exist: only filtering and fusion run
        return (["reconstruct", template, "-o", out, *FAST, "--no-visibility"],
                lambda: _fused_points(out / "fused.ply") > 0)
    if cmd == "evaluate":
        return ["evaluate", template / "gt.ply", template / "gt.ply", "--json"], lambda: True
    if cmd == "synth":
        return (["synth", out, "--size", "32x24", "--views", "2", "--gt-points", "500", "--supersample", "1"],
                lambda: (out / "pair.txt").exists())
    if cmd == "export-colmap":
        return ["export-colmap", template, depth_run / "depths", "-o", out], lambda: (out / "sparse").exists()
    if cmd in ("colmap", "sfm"):  # no model or photos: accepted values end in the file error
        return [cmd, out / "missing", out / "missing2", "-o", out / "o"] if cmd == "colmap" else \
            [cmd, out / "missing", "-o", out / "o"], None
    return None, None


FUZZ_CASES = [(c, o, a) for c, o, a in numeric_options() if c != "demo"]  # demo: parsing only (minutes a run)


@pytest.mark.parametrize("cmd, opt, action", FUZZ_CASES, ids=lambda x: x if isinstance(x, str) else "")
def test_option_fuzz(cmd, opt, action, template, depth_run, tmp_path, capsys):
    """Each edge value of each numeric option through ``rmvsnet.cli.main``: exit 2 and one line, or exit 0
    with a complete output; never a traceback, never exit 0 with an empty or partial output."""
    rng = action.type.element if isinstance(action.type, NumberList) else action.type
    for i, text in enumerate(EDGES[:7] + (["1.5"] if rng.integer else [])):
        out = tmp_path / f"o{i}"
        base, complete = _base(cmd, template, depth_run, out)
        extra = [f"{opt}={text}"]  # evaluate --scan goes with --dtu: an in-range value is refused for that
        if cmd == "evaluate" and opt == "--tolerances":
            continue  # only read with --eth3d; its parsing is checked above
        rc, stdout, err = run_cli(capsys, [*base, *extra])
        assert "Traceback" not in err, (cmd, opt, text, err)
        if rc == 0:
            assert expected_ok(text, rng), f"{cmd} {opt}={text} accepted an out-of-range value"
            assert complete is not None and complete(), f"{cmd} {opt}={text}: exit 0 without a complete output"
        else:
            assert_user_error(rc, err, None)
            if not expected_ok(text, rng):
                assert opt in err, err


def test_reconstruct_thresholds_of_the_issue(template, depth_run, tmp_path, capsys):
    """#19: --prob-thresh nan / 2, --reproj-px -1, --rel-depth nan exited 0 with an empty cloud."""
    for extra, opt in [(["--prob-thresh", "nan"], "--prob-thresh"), (["--prob-thresh", "2"], "--prob-thresh"),
                       (["--reproj-px", "-1"], "--reproj-px"), (["--rel-depth", "nan"], "--rel-depth"),
                       (["--min-consistent", "11"], "--min-consistent")]:
        out = tmp_path / "o"
        rc, _, err = run_cli(capsys, ["reconstruct", template, "-o", out, *FAST, *extra])
        line = assert_user_error(rc, err, None, out, match=opt)
        assert "expected" in line and not (out / "fused.ply").exists()


def test_tracebacks_of_the_issue_are_one_line(template, tmp_path, capsys):
    """#19 item 8: --scale inf, --scale 0.001 (the image shrinks to nothing), evaluate --downsample 1e-12."""
    out = tmp_path / "o"
    rc, _, err = run_cli(capsys, ["depth", template, "-o", out, *FAST, "--scale", "inf"])
    assert_user_error(rc, err, None, out, match="--scale")
    rc, _, err = run_cli(capsys, ["depth", template, "-o", out, *FAST, "--scale", "0.001"])
    line = assert_user_error(rc, err, template / "images", out, match="--scale")
    assert "16x16" in line and "64x48" in line
    rc, _, err = run_cli(capsys, ["evaluate", template / "gt.ply", template / "gt.ply", "--downsample", "1e-12"])
    assert_user_error(rc, err, template / "gt.ply", match="--downsample")


def test_voxel_downsample_refuses_a_voxel_too_small():
    from rmvsnet.errors import InputError
    from rmvsnet.pipeline.evaluation import MAX_VOXELS_PER_AXIS, min_voxel_size, voxel_downsample

    pts = np.array([[0.0, 0, 0], [3.0, 1, 0], [3.0, 1.02, 0]])
    assert min_voxel_size(pts) == pytest.approx(3.0 / MAX_VOXELS_PER_AXIS)
    with pytest.raises(InputError, match="too small"):
        voxel_downsample(pts, 1e-12)
    assert len(voxel_downsample(pts, 0.1)) == 2  # the two points 0.02 apart share a voxel


def test_subprocess_exit_codes(template, tmp_path):
    """The real exit code and stderr of the installed script: a value the parser refuses, and one that
    passes it but shrinks the images to nothing."""
    out = tmp_path / "o"
    for argv, names in [
        (["reconstruct", template, "-o", out, *FAST, "--prob-thresh", "nan"], None),
        (["depth", template, "-o", out, *FAST, "--scale", "0.001"], template / "images"),
    ]:
        r = run_subprocess(argv)
        assert_user_error(r.returncode, r.stderr, names, out)


def test_evaluate_options_that_would_be_ignored_or_leave_nothing(template, tmp_path, capsys):
    """--tolerances without --eth3d was silently ignored; a --max-dist below every distance printed n/a
    metrics with exit 0."""
    from rmvsnet.pipeline.pointcloud import read_ply, write_ply

    gt = template / "gt.ply"
    rc, _, err = run_cli(capsys, ["evaluate", gt, gt, "--tolerances", "0.01,0.02"])
    assert_user_error(rc, err, None, match="--tolerances goes with --eth3d")
    shifted = tmp_path / "shifted.ply"
    pts = read_ply(gt)[0]
    write_ply(shifted, pts + 0.1 * (pts.max(0) - pts.min(0)))  # every distance is > 0
    rc, _, err = run_cli(capsys, ["evaluate", shifted, gt, "--max-dist", "1e-30"])
    assert_user_error(rc, err, shifted, match="--max-dist")
    rc, out, _ = run_cli(capsys, ["evaluate", shifted, gt, "--max-dist", "1e30", "--json"])
    assert rc == 0 and '"accuracy"' in out
