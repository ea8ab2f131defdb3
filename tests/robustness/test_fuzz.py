"""Fuzzing the readers: mutated ``cam.txt``, ``pair.txt`` and PFM files (byte flips, truncations,
token swaps, numeric edge values) fed to ``read_cam``, ``read_pair``, ``read_pfm`` and
``Scene.from_folder``. The only exception allowed is :class:`InputError`; what is accepted must be
sane (finite cameras, pair ids that exist, arrays of the declared shape)."""

from __future__ import annotations

import shutil
import tempfile
from pathlib import Path

import numpy as np
import pytest
from _robustness_corpus import template_scene
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from rmvsnet.data.io import read_cam, read_pair, read_pfm, read_pfm_shape
from rmvsnet.data.scene import Scene
from rmvsnet.errors import InputError

FUZZ = settings(max_examples=150, deadline=None, database=None, derandomize=True,
                suppress_health_check=[HealthCheck.too_slow])

EDGE_TOKENS = ["0", "-0", "1", "-1", "2", "nan", "NaN", "inf", "-inf", "1e308", "-1e308", "1e999", "1e-320",
               "5e-324", "4294967296", "-9223372036854775809", "9" * 40, "0x10", "1_0", "abc", "", "1.5", "٣", "\x00",
               "extrinsic", "intrinsic", "#", "1e", "--1", "+3"]


@pytest.fixture(scope="module")
def template(tmp_path_factory) -> Path:
    return template_scene(tmp_path_factory)


@pytest.fixture(scope="module")
def work(template):
    d = Path(tempfile.mkdtemp(prefix="rmvsnet-fuzz-"))
    shutil.copytree(template, d / "scene")
    yield d
    shutil.rmtree(d, ignore_errors=True)


# ----------------------------------------------------------------------------- mutations


@st.composite
def text_mutation(draw, text: str) -> bytes:
    """1-3 of: byte flip, truncation, token swap, token replaced by an edge value, line dropped or doubled."""
    data = text
    for _ in range(draw(st.integers(1, 3))):
        op = draw(st.sampled_from(["flip", "truncate", "swap", "edge", "drop_line", "dup_line", "insert"]))
        toks = data.split(" ")
        if op == "flip" and data:
            raw = bytearray(data.encode("utf-8", "surrogateescape"))
            i = draw(st.integers(0, len(raw) - 1))
            raw[i] = draw(st.integers(0, 255))
            data = raw.decode("utf-8", "surrogateescape")
        elif op == "truncate":
            data = data[: draw(st.integers(0, len(data)))]
        elif op == "swap" and len(toks) > 1:
            i, j = draw(st.integers(0, len(toks) - 1)), draw(st.integers(0, len(toks) - 1))
            toks[i], toks[j] = toks[j], toks[i]
            data = " ".join(toks)
        elif op == "edge" and toks:
            # tokens are separated by spaces or newlines: replace inside a line
            lines = data.split("\n")
            li = draw(st.integers(0, len(lines) - 1))
            words = lines[li].split(" ")
            words[draw(st.integers(0, len(words) - 1))] = draw(st.sampled_from(EDGE_TOKENS))
            lines[li] = " ".join(words)
            data = "\n".join(lines)
        elif op in ("drop_line", "dup_line"):
            lines = data.split("\n")
            li = draw(st.integers(0, len(lines) - 1))
            lines[li : li + 1] = [] if op == "drop_line" else [lines[li]] * 2
            data = "\n".join(lines)
        elif op == "insert":
            i = draw(st.integers(0, len(data)))
            data = data[:i] + draw(st.sampled_from([" ", "\n", "\r\n", "\t", "\x0c", " 7 ", "\n\n", "-"])) + data[i:]
    return data.encode("utf-8", "surrogateescape")


@st.composite
def pfm_mutation(draw, raw: bytes) -> bytes:
    """Header lines replaced by edge values, byte flips (mostly in the header), truncations."""
    data = bytearray(raw)
    for _ in range(draw(st.integers(1, 3))):
        op = draw(st.sampled_from(["flip_header", "flip", "truncate", "header_line", "append"]))
        if op == "flip_header" and data:
            i = draw(st.integers(0, min(len(data), 24) - 1))
            data[i] = draw(st.integers(0, 255))
        elif op == "flip" and data:
            i = draw(st.integers(0, len(data) - 1))
            data[i] = draw(st.integers(0, 255))
        elif op == "truncate":
            data = data[: draw(st.integers(0, len(data)))]
        elif op == "header_line":
            parts = bytes(data).split(b"\n", 3)
            if len(parts) == 4:
                k = draw(st.integers(0, 2))
                parts[k] = draw(st.sampled_from([b"Pf", b"PF", b"P6", b"", b"64 48", b"48 64", b"0 0", b"1 1",
                                                 b"99999999 99999999", b"-1", b"1", b"0", b"nan", b"inf", b"64\t48",
                                                 b"64 48 1", b"1e9", b"\xff\xfe"]))
                data = bytearray(b"\n".join(parts))
        elif op == "append":
            data += bytes(draw(st.integers(1, 64)))
    return bytes(data)


# ----------------------------------------------------------------------------- properties


def _check_cam(cam) -> None:
    assert cam.extrinsic.shape == (4, 4) and cam.intrinsic.shape == (3, 3)
    assert np.isfinite(cam.extrinsic).all() and np.isfinite(cam.intrinsic).all()
    assert np.isfinite(cam.depth_min)


def test_fuzz_read_cam(template, work):
    text = (template / "cams" / "00000000_cam.txt").read_text()
    path = work / "00000000_cam.txt"

    @FUZZ
    @given(text_mutation(text))
    def run(data):
        path.write_bytes(data)
        try:
            cam = read_cam(path)
        except InputError as e:
            assert str(path) in str(e)
            return
        _check_cam(cam)

    run()


def test_fuzz_read_pair(template, work):
    text = (template / "pair.txt").read_text()
    path = work / "pair.txt"

    @FUZZ
    @given(text_mutation(text))
    def run(data):
        path.write_bytes(data)
        try:
            pairs = read_pair(path)
        except InputError as e:
            assert str(path) in str(e)
            return
        assert pairs and all(isinstance(k, int) and k >= 0 for k in pairs)
        for ref, srcs in pairs.items():
            ids = [s for s, _ in srcs]
            assert ref not in ids and len(set(ids)) == len(ids)
            assert all(np.isfinite(sc) for _, sc in srcs)

    run()


def test_fuzz_read_pfm(template, work):
    raw = (template / "depths" / "00000000.pfm").read_bytes()
    path = work / "x.pfm"

    @FUZZ
    @given(pfm_mutation(raw))
    def run(data):
        path.write_bytes(data)
        try:
            shape = read_pfm_shape(path)
        except InputError as e:
            assert str(path) in str(e)
            with pytest.raises(InputError):
                read_pfm(path)
            return
        a = read_pfm(path)
        assert a.dtype == np.float32 and (a.shape + (1,))[:3] == shape

    run()


def test_fuzz_scene_from_folder(template, work):
    """Mutate the last view's cam, pair.txt or the last GT PFM of a real scene, then read the scene."""
    scene = work / "scene"
    targets = {"cam": scene / "cams" / "00000003_cam.txt", "pair": scene / "pair.txt",
               "gt": scene / "depths" / "00000003.pfm"}
    originals = {k: p.read_bytes() for k, p in targets.items()}
    mutation = st.one_of(
        st.tuples(st.just("cam"), text_mutation(originals["cam"].decode())),
        st.tuples(st.just("pair"), text_mutation(originals["pair"].decode())),
        st.tuples(st.just("gt"), pfm_mutation(originals["gt"])),
    )

    @FUZZ
    @given(mutation)
    def run(case):
        which, data = case
        targets[which].write_bytes(data)
        try:
            s = Scene.from_folder(scene)
        except InputError as e:
            assert e.path is not None and Path(e.path).exists() or "not found" in e.message or "no image" in e.message
            return
        finally:
            targets[which].write_bytes(originals[which])
        for v in s.views.values():
            _check_cam(v.cam)
            assert all(src in s.views for src, _ in v.sources)

    run()
