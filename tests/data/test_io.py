import numpy as np
import pytest
from _cameras import look_at

from rmvsnet.data.io import (
    CamFile,
    read_cam,
    read_image,
    read_pair,
    read_pfm,
    write_cam,
    write_image,
    write_pair,
    write_pfm,
)
from rmvsnet.errors import InputError

K = np.array([[361.54, 0, 82.9], [0, 360.4, 66.38], [0, 0, 1]])


def _cam(**kw):
    return CamFile(look_at([1, 2, -5], [0, 0, 0]), K.copy(), **kw)


def _cam_text(depth_line, extrinsic=None, intrinsic=None):
    E = look_at([1, 2, -5], [0, 0, 0]) if extrinsic is None else extrinsic
    Km = K if intrinsic is None else intrinsic
    rows = ["extrinsic"] + [" ".join(map(str, r)) for r in E] + ["", "intrinsic"]
    rows += [" ".join(map(str, r)) for r in Km] + ["", depth_line]
    return "\n".join(rows) + "\n"


@pytest.mark.parametrize(
    "line, dmin, interval, num, dmax",
    [
        ("425.0 2.5", 425.0, 2.5, None, None),  # DEPTH_MIN DEPTH_INTERVAL
        ("425.0 2.5 192", 425.0, 2.5, 192, 425.0 + 2.5 * 191),
        ("425.0 2.5 192 935.0", 425.0, 2.5, 192, 935.0),
        ("425.0 935.0", 425.0, None, None, 935.0),  # PatchmatchNet/IterMVS: DEPTH_MIN DEPTH_MAX
    ],
)
def test_cam_depth_line_variants(tmp_path, line, dmin, interval, num, dmax):
    p = tmp_path / "00000000_cam.txt"
    p.write_text(_cam_text(line))
    c = read_cam(p)
    assert (c.depth_min, c.depth_interval, c.depth_num) == (dmin, interval, num)
    assert c.depth_max == pytest.approx(dmax) if dmax is not None else c.depth_max is None
    assert np.allclose(c.intrinsic, K) and np.allclose(c.extrinsic, look_at([1, 2, -5], [0, 0, 0]))
    # round trip
    q = tmp_path / "rt_cam.txt"
    write_cam(q, c)
    c2 = read_cam(q)
    assert np.array_equal(c2.extrinsic, c.extrinsic) and np.array_equal(c2.intrinsic, c.intrinsic)
    assert (c2.depth_min, c2.depth_interval, c2.depth_num) == (c.depth_min, c.depth_interval, c.depth_num)
    assert c2.depth_max == pytest.approx(c.depth_max) if c.depth_max else c2.depth_max is None


@pytest.mark.parametrize(
    "text, match",
    [
        (_cam_text("425 2.5").replace("intrinsic\n361.54 0.0 82.9", "intrinsic\n361.54 0.0"), "intrinsic"),
        (_cam_text("425 abc 192"), "non-numeric"),
        (_cam_text("425 nan 192"), "non-finite"),
        (_cam_text("425 2.5").replace("361.54", "inf", 1), "non-finite"),
        (_cam_text("935 2.5 3 500"), "d_min < d_max"),
        (_cam_text("-1 900"), "d_min < d_max"),
        (_cam_text("425 -2.5"), "INTERVAL must be > 0"),
        (_cam_text("425 2.5 1.5"), "DEPTH_NUM"),
        (_cam_text("425 2.5", extrinsic=np.diag([1.0, 1, -1, 1])), "orthonormal with det"),
        (_cam_text("425 2.5", extrinsic=np.diag([2.0, 1, 1, 1])), "orthonormal"),
        (_cam_text("425 2.5", intrinsic=np.diag([0.0, 300, 1])), "focal"),
        ("extrinsic\n1 0 0 0\n", "intrinsic"),
        ("", "missing"),
    ],
)
def test_malformed_cam_names_file_and_problem(tmp_path, text, match):
    p = tmp_path / "00000003_cam.txt"
    p.write_text(text)
    with pytest.raises(InputError, match=match) as e:
        c = read_cam(p)
        from rmvsnet.data.io import validate_cam

        validate_cam(c, p)
    assert str(p) in str(e.value)


def test_missing_cam_file(tmp_path):
    with pytest.raises(InputError, match="not found") as e:
        read_cam(tmp_path / "nope_cam.txt")
    assert "nope_cam.txt" in str(e.value)


def test_pair_roundtrip(tmp_path):
    pairs = {0: [(1, 30.5), (2, 10.25)], 1: [(0, 30.5)], 2: [(0, 10.25), (1, 1e-3)]}
    write_pair(tmp_path / "pair.txt", pairs)
    assert read_pair(tmp_path / "pair.txt") == pairs


@pytest.mark.parametrize(
    "text, match",
    [
        ("", "empty"),
        ("2\n0\n1 1 5.0\n", "truncated"),
        ("1\n0\n2 1 5.0\n", "truncated"),
        ("1\n0\n1 0 5.0\n", "itself"),
        ("x\n", "integer"),
        ("1\n0\n1 1 5.0\n7 7\n", "unexpected tokens"),
        ("1\n0\n1 1 abc\n", "numeric score"),
        ("2\n0\n1 1 5.0\n0\n1 1 5.0\n", "twice"),
    ],
)
def test_bad_pair_files(tmp_path, text, match):
    p = tmp_path / "pair.txt"
    p.write_text(text)
    with pytest.raises(InputError, match=match) as e:
        read_pair(p)
    assert "pair.txt" in str(e.value)


@pytest.mark.parametrize("shape", [(7, 5), (4, 6, 3)])
def test_pfm_roundtrip_bit_exact(tmp_path, shape):
    a = np.random.default_rng(0).standard_normal(shape).astype(np.float32)
    a.flat[0] = np.float32(1e-38)
    write_pfm(tmp_path / "x.pfm", a)
    b = read_pfm(tmp_path / "x.pfm")
    assert b.dtype == np.float32 and b.shape == shape and a.tobytes() == b.tobytes()
    raw = (tmp_path / "x.pfm").read_bytes()
    assert raw.startswith(b"PF\n" if len(shape) == 3 else b"Pf\n")


def test_pfm_rows_are_bottom_to_top_and_big_endian_is_read(tmp_path):
    a = np.arange(6, dtype=np.float32).reshape(2, 3)
    # hand-made big-endian file: positive scale, bottom row first
    body = np.flipud(a).astype(">f4").tobytes()
    (tmp_path / "be.pfm").write_bytes(b"Pf\n3 2\n1.0\n" + body)
    assert np.array_equal(read_pfm(tmp_path / "be.pfm"), a)


@pytest.mark.parametrize(
    "data, match",
    [
        (b"P6\n3 2\n-1\n" + bytes(24), "header"),
        (b"Pf\n3 x\n-1\n" + bytes(24), "size line"),
        (b"Pf\n3 2\n-1\n" + bytes(23), "truncated"),
        (b"Pf\n3 2\n0\n" + bytes(24), "scale"),
    ],
)
def test_bad_pfm(tmp_path, data, match):
    p = tmp_path / "bad.pfm"
    p.write_bytes(data)
    with pytest.raises(InputError, match=match) as e:
        read_pfm(p)
    assert "bad.pfm" in str(e.value)


def test_image_roundtrip_and_truncated(tmp_path):
    img = np.random.default_rng(1).random((8, 12, 3)).astype(np.float32)
    write_image(tmp_path / "a.png", img)
    back = read_image(tmp_path / "a.png")
    assert back.shape == (8, 12, 3) and np.abs(back - img).max() <= 0.5 / 255 + 1e-6
    raw = (tmp_path / "a.png").read_bytes()
    (tmp_path / "t.png").write_bytes(raw[: len(raw) // 2])
    with pytest.raises(InputError, match="unreadable or truncated") as e:
        read_image(tmp_path / "t.png")
    assert "t.png" in str(e.value)


def test_writes_are_atomic_no_temp_left(tmp_path):
    write_pfm(tmp_path / "d.pfm", np.zeros((2, 2), np.float32))
    write_cam(tmp_path / "c_cam.txt", _cam(depth_min=1.0, depth_max=2.0))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["c_cam.txt", "d.pfm"]
