"""Fuzzing the PLY reader: a small cloud cut at every byte offset and its header bytes flipped,
parsed in-process by ``read_ply``. A cut file is an error naming the file at every offset but the
ones where the file is complete; a flipped header is an error or reads the very same points."""

from __future__ import annotations

import numpy as np
import pytest

from rmvsnet.errors import InputError
from rmvsnet.pipeline.pointcloud import read_ply, write_ply

PTS = np.array([[0.0, 0.5, 1.0], [1.0, -2.0, 3.5], [0.25, 0.75, -1.0], [4.0, 5.0, 6.0]])
COLS = np.array([[255, 0, 0], [0, 255, 0], [0, 0, 255], [10, 20, 30]], dtype=np.uint8)


def _ascii_mesh() -> bytes:
    """An ASCII PLY with a face element after the vertices (list property), written by hand."""
    head = ("ply\nformat ascii 1.0\ncomment by hand\nelement vertex 4\nproperty double x\nproperty double y\n"
            "property double z\nproperty uchar red\nproperty uchar green\nproperty uchar blue\nelement face 2\n"
            "property list uchar int vertex_indices\nend_header\n")
    rows = [" ".join([*(repr(float(v)) for v in p), *(str(int(c)) for c in col)])
            for p, col in zip(PTS, COLS, strict=True)]
    return (head + "\n".join(rows) + "\n3 0 1 2\n3 1 2 3\n").encode()


def _binary_mesh() -> bytes:
    """A big-endian binary PLY with a face element before the vertices (walked item by item)."""
    head = (b"ply\nformat binary_big_endian 1.0\nelement face 2\nproperty list uchar int vertex_indices\n"
            b"element vertex 4\nproperty float x\nproperty float y\nproperty float z\nend_header\n")
    faces = b"".join(bytes([3]) + np.array(f, ">i4").tobytes() for f in ([0, 1, 2], [1, 2, 3]))
    return head + faces + PTS.astype(">f4").tobytes()


@pytest.fixture(scope="module")
def clouds(tmp_path_factory) -> dict[str, bytes]:
    d = tmp_path_factory.mktemp("ply")
    write_ply(d / "c.ply", PTS, COLS, np.tile([0.0, 0.0, 1.0], (4, 1)))
    return {"binary": (d / "c.ply").read_bytes(), "ascii_mesh": _ascii_mesh(), "binary_mesh": _binary_mesh()}


def _accepts(raw: bytes) -> bool:
    """Whether an independent count says the ASCII file is complete: its header and 4 + 2 full body lines."""
    if b"end_header\n" not in raw:
        return False
    body = raw.split(b"end_header\n", 1)[1]
    lines = body.split(b"\n")
    full = [ln for ln in lines if ln.strip()]
    return len(full) == 6 and all(len(ln.split()) in (4, 6) for ln in full) and full[-1] == b"3 1 2 3"


@pytest.mark.parametrize("kind", ["binary", "ascii_mesh", "binary_mesh"])
def test_truncation_at_every_offset(clouds, kind, tmp_path):
    raw = clouds[kind]
    path = tmp_path / "cut.ply"
    pts, _ = read_ply(_write(path, raw))
    assert np.allclose(pts, PTS, atol=1e-6)  # the whole file reads back
    accepted = []
    for n in range(len(raw)):
        path.write_bytes(raw[:n])
        try:
            pts, _ = read_ply(path)
        except InputError as e:
            assert str(path) in str(e)
            continue
        assert np.allclose(pts, PTS, atol=1e-6), f"cut at {n} of {len(raw)} read as {pts}"
        accepted.append(n)
    if kind.startswith("binary"):
        assert accepted == [], f"truncated binary files accepted at offsets {accepted}"
    else:  # ASCII: only a cut in the trailing newline leaves a complete file
        assert accepted == [n for n in range(len(raw)) if _accepts(raw[:n])] == [len(raw) - 1]


def _write(path, raw: bytes):
    path.write_bytes(raw)
    return path


@pytest.mark.parametrize("kind", ["binary", "ascii_mesh", "binary_mesh"])
def test_header_byte_flips(clouds, kind, tmp_path):
    """Every header byte replaced by each of a few values: an error naming the file, or the same points
    (a flip inside a comment or a property name the reader does not use changes nothing)."""
    raw = clouds[kind]
    end = raw.index(b"end_header") + len(b"end_header\n")
    path = tmp_path / "flip.ply"
    outcomes = {"error": 0, "same": 0}
    for i in range(end):
        for b in {raw[i] ^ 0x01, ord("9"), ord(" "), ord("\n"), 0xFF} - {raw[i]}:
            data = bytearray(raw)
            data[i] = b
            path.write_bytes(bytes(data))
            try:
                pts, _ = read_ply(path)
            except InputError as e:
                assert str(path) in str(e)
                outcomes["error"] += 1
                continue
            assert pts.shape == PTS.shape and np.allclose(pts, PTS, atol=1e-6), \
                f"byte {i} {raw[i]:#x}->{b:#x} read as {pts}"
            outcomes["same"] += 1
    assert outcomes["error"] > outcomes["same"] > 0  # most flips break the header; comment flips do not
