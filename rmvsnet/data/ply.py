"""PLY point clouds: a strict reader and an atomic binary writer.

The reader takes ``ascii``, ``binary_little_endian`` and ``binary_big_endian`` 1.0 files and returns
the ``vertex`` element's ``x y z`` (any scalar type) and ``red green blue`` when present; other
elements (faces of a mesh, ...) are walked and checked but not returned. It accepts a file only when
the body holds exactly what the header declares: a short body (a truncated download, an interrupted
copy), data left over after the declared elements (a header that under-counts its vertices), a header
line that is not PLY, an unknown property type, a non-numeric ASCII value, non-finite coordinates or
no vertex at all are :class:`~rmvsnet.errors.InputError` naming the file and what was expected, never
points made up from whatever bytes were there.
"""

from __future__ import annotations

import os
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from rmvsnet.data.io import atomic_path, open_binary
from rmvsnet.errors import InputError

__all__ = ["PLY_TYPES", "read_ply_file", "write_ply_file"]

#: PLY scalar type names (both spellings of the spec) -> numpy type code
PLY_TYPES = {"char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1", "short": "i2", "int16": "i2",
             "ushort": "u2", "uint16": "u2", "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
             "float": "f4", "float32": "f4", "double": "f8", "float64": "f8"}
_FORMATS = {"ascii": None, "binary_little_endian": "<", "binary_big_endian": ">"}
_HEADER_MAX = 1 << 20  # bytes; a real header is a few hundred
_WHAT = "a PLY point cloud (ply, format, element vertex N with x y z, end_header, then the data)"


@dataclass
class _Property:
    name: str
    type: str  # numpy code
    count_type: str | None = None  # numpy code of a list's length; None for a scalar


@dataclass
class _Element:
    name: str
    count: int
    props: list[_Property] = field(default_factory=list)

    @property
    def fixed(self) -> bool:
        return all(p.count_type is None for p in self.props)


def _parse_header(raw: bytes, path) -> tuple[str, list[_Element], int]:
    """(format, elements, header bytes) from the start of a PLY file."""
    if not raw.startswith(b"ply"):
        raise InputError(f"does not start with 'ply'; expected {_WHAT}", path)
    m = re.search(rb"(^|\n)end_header[ \t]*\r?\n", raw[:_HEADER_MAX])
    if m is None:
        raise InputError(f"no 'end_header' line in the first {_HEADER_MAX} bytes (truncated or not a PLY); "
                         f"expected {_WHAT}", path)
    fmt, elements = None, []
    lines = raw[: m.start()].split(b"\n")
    for num, line in enumerate(lines, 1):
        line = line.rstrip(b"\r")
        words = line.split()
        if num == 1:
            if line.strip() != b"ply":
                raise InputError(f"first line is {line[:20]!r}; expected {_WHAT}", path)
            continue
        if not words or words[0] in (b"comment", b"obj_info"):
            continue
        try:
            text = line.decode("ascii")
        except UnicodeDecodeError:
            raise InputError(f"header line {num} holds non-ASCII bytes {line[:30]!r}; expected {_WHAT}",
                             path) from None
        w = text.split()
        if w[0] == "format":
            if fmt is not None or elements or len(w) != 3 or w[1] not in _FORMATS or w[2] != "1.0":
                raise InputError(f"bad format line {text[:60]!r} (header line {num}); expected one 'format ascii|"
                                 "binary_little_endian|binary_big_endian 1.0' before the elements", path)
            fmt = w[1]
        elif w[0] == "element":
            if len(w) != 3 or not re.fullmatch(r"\d{1,15}", w[2]):
                raise InputError(f"bad element line {text[:60]!r} (header line {num}); expected 'element NAME "
                                 "COUNT' with a non-negative integer COUNT", path)
            if any(e.name == w[1] for e in elements):
                raise InputError(f"element {w[1]!r} declared twice (header line {num})", path)
            elements.append(_Element(w[1], int(w[2])))
        elif w[0] == "property":
            if not elements:
                raise InputError(f"property before any element (header line {num}); expected 'element NAME COUNT' "
                                 "first", path)
            if len(w) == 5 and w[1] == "list":
                ctype, itype, name = w[2], w[3], w[4]
                for t in (ctype, itype):
                    if t not in PLY_TYPES:
                        raise InputError(f"unknown property type {t!r} (header line {num}); expected one of "
                                         f"{', '.join(PLY_TYPES)}", path)
                if PLY_TYPES[ctype][0] == "f":
                    raise InputError(f"list length type {ctype!r} is not an integer type (header line {num})", path)
                prop = _Property(name, PLY_TYPES[itype], PLY_TYPES[ctype])
            elif len(w) == 3:
                if w[1] not in PLY_TYPES:
                    raise InputError(f"unknown property type {w[1]!r} (header line {num}); expected one of "
                                     f"{', '.join(PLY_TYPES)}", path)
                prop = _Property(w[2], PLY_TYPES[w[1]])
            else:
                raise InputError(f"bad property line {text[:60]!r} (header line {num}); expected 'property TYPE "
                                 "NAME' or 'property list COUNT_TYPE TYPE NAME'", path)
            if any(p.name == prop.name for p in elements[-1].props):
                raise InputError(f"property {prop.name!r} of element {elements[-1].name!r} declared twice", path)
            elements[-1].props.append(prop)
        else:
            raise InputError(f"unexpected header line {num}: {text[:60]!r}; expected format, element, property, "
                             "comment or end_header", path)
    if fmt is None:
        raise InputError(f"no format line; expected {_WHAT}", path)
    vertex = next((e for e in elements if e.name == "vertex"), None)
    if vertex is None:
        raise InputError(f"no 'element vertex'; expected {_WHAT}", path)
    if not vertex.fixed:
        raise InputError("the vertex element has a list property; expected scalar vertex properties", path)
    for axis in "xyz":
        if not any(p.name == axis for p in vertex.props):
            raise InputError(f"the vertex element has no property {axis!r}; expected x y z", path)
    return fmt, elements, m.end()


def _row_dtype(el: _Element, order: str) -> np.dtype:
    return np.dtype([(p.name, order + p.type) for p in el.props])


def _skip_binary(f, el: _Element, order: str, path) -> None:
    """Walk past an element with list properties, item by item (each list's length is in the data)."""
    for _ in range(el.count):
        for p in el.props:
            n = 1
            if p.count_type is not None:
                raw = f.read(np.dtype(p.count_type).itemsize)
                if len(raw) < np.dtype(p.count_type).itemsize:
                    raise InputError(f"truncated PLY: the data ends inside element {el.name!r}; expected "
                                     f"{el.count} items", path)
                n = int(np.frombuffer(raw, order + p.count_type)[0])
                if n < 0:
                    raise InputError(f"negative list length {n} in element {el.name!r}", path)
            size = n * np.dtype(p.type).itemsize
            if len(f.read(size)) < size:
                raise InputError(f"truncated PLY: the data ends inside element {el.name!r}; expected "
                                 f"{el.count} items", path)


def _read_binary(f, size: int, start: int, elements: list[_Element], order: str, path) -> np.ndarray:
    f.seek(start)
    vertices = None
    for el in elements:
        if el.fixed:
            dt = _row_dtype(el, order)
            need = el.count * dt.itemsize
            have = size - f.tell()
            if have < need:  # before reading: a lying count must not allocate gigabytes
                raise InputError(f"truncated PLY: element {el.name!r} declares {el.count} items of {dt.itemsize} "
                                 f"bytes ({need} bytes) but only {have} bytes follow", path)
            if el.name == "vertex":
                vertices = np.frombuffer(f.read(need), dtype=dt, count=el.count)
            else:
                f.seek(need, os.SEEK_CUR)
        else:
            _skip_binary(f, el, order, path)
    left = size - f.tell()
    if left:
        raise InputError(f"{left} bytes after the data the header declares; the element counts do not match the "
                         "body (a wrong vertex count?)", path)
    return vertices


def _read_ascii(body: bytes, elements: list[_Element], path) -> np.ndarray:
    try:
        text = body.decode("ascii")
    except UnicodeDecodeError as e:
        raise InputError(f"non-ASCII byte in the ASCII body (offset {e.start} after end_header); expected numbers",
                         path) from None
    lines = [ln for ln in text.splitlines() if ln.strip()]
    pos, vertices = 0, None
    for el in elements:
        if len(lines) - pos < el.count:
            raise InputError(f"truncated PLY: element {el.name!r} declares {el.count} lines but only "
                             f"{len(lines) - pos} remain", path)
        rows = [ln.split() for ln in lines[pos : pos + el.count]]
        if el.fixed:
            bad = next((i for i, r in enumerate(rows) if len(r) != len(el.props)), None)
            if bad is not None:
                raise InputError(f"line {pos + bad + 1} of the body holds {len(rows[bad])} values; expected "
                                 f"{len(el.props)} for element {el.name!r}", path)
        else:
            for i, r in enumerate(rows):
                need, k = 0, 0
                for p in el.props:
                    if p.count_type is None:
                        need, k = need + 1, k + 1
                        continue
                    n = int(r[k]) if k < len(r) and r[k].isdigit() else -1
                    if n < 0:
                        raise InputError(f"line {pos + i + 1} of the body: bad list length in element {el.name!r}",
                                         path)
                    need, k = need + 1 + n, k + 1 + n
                if len(r) != need:
                    raise InputError(f"line {pos + i + 1} of the body holds {len(r)} values; expected {need} for "
                                     f"element {el.name!r}", path)
        if el.name == "vertex":
            try:
                vals = np.array(rows, dtype=np.float64).reshape(el.count, len(el.props))
            except ValueError:
                raise InputError(f"non-numeric value in the vertex lines (body lines {pos + 1}-{pos + el.count})",
                                 path) from None
            vertices = np.empty(el.count, dtype=_row_dtype(el, "="))
            for j, p in enumerate(el.props):
                vertices[p.name] = vals[:, j]
        pos += el.count
    if pos != len(lines):
        raise InputError(f"{len(lines) - pos} lines after the data the header declares; the element counts do not "
                         "match the body (a wrong vertex count?)", path)
    return vertices


def read_ply_file(path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray | None]:
    """Read a PLY point cloud (module docstring for what is refused).

    Returns:
        points (N, 3) float64, N >= 1, all finite; colors (N, 3) float64 in [0, 1] from the vertex
        ``red green blue`` (integers scaled by their type's maximum), or None without them.

    Raises:
        InputError: naming the file and what was expected.

    Example:
        >>> import tempfile, pathlib
        >>> p = pathlib.Path(tempfile.mkdtemp()) / "c.ply"
        >>> _ = p.write_text("ply\\nformat ascii 1.0\\nelement vertex 2\\nproperty float x\\nproperty float y\\n"
        ...                  "property float z\\nend_header\\n0 0 1\\n1 2 3\\n")
        >>> pts, cols = read_ply_file(p)
        >>> pts.tolist(), cols
        ([[0.0, 0.0, 1.0], [1.0, 2.0, 3.0]], None)
        >>> _ = p.write_text(p.read_text()[:-2])  # the last line cut short
        >>> read_ply_file(p)
        Traceback (most recent call last):
        ...
        rmvsnet.errors.InputError: ...c.ply: line 2 of the body holds 2 values; expected 3 for element 'vertex'
    """
    path = Path(path)
    with open_binary(path, _WHAT) as f:
        try:
            size = os.fstat(f.fileno()).st_size
            head = f.read(_HEADER_MAX)
            fmt, elements, start = _parse_header(head, path)
            if _FORMATS[fmt] is None:
                f.seek(start)
                vertices = _read_ascii(f.read(), elements, path)
            else:
                vertices = _read_binary(f, size, start, elements, _FORMATS[fmt], path)
        except OSError as e:
            raise InputError(f"cannot read ({e.strerror or e.__class__.__name__}); expected {_WHAT}",
                             path) from None
    if len(vertices) == 0:
        raise InputError(f"no points (element vertex 0); expected {_WHAT}", path)
    pts = np.stack([vertices[a].astype(np.float64) for a in "xyz"], axis=1)
    finite = np.isfinite(pts).all(axis=1)
    if not finite.all():
        raise InputError(f"{int((~finite).sum())} of {len(pts)} points have non-finite coordinates", path)
    names = vertices.dtype.names
    colors = None
    if all(c in names for c in ("red", "green", "blue")):
        cols = [vertices[c] for c in ("red", "green", "blue")]
        kind = vertices.dtype["red"]
        if kind.kind in "iu":
            colors = np.stack(cols, axis=1).astype(np.float64) / float(np.iinfo(kind).max)
        else:
            colors = np.stack(cols, axis=1).astype(np.float64)
        colors = np.clip(np.nan_to_num(colors, nan=0.0), 0.0, 1.0)
    return pts, colors


def write_ply_file(path: str | os.PathLike, points: np.ndarray, colors: np.ndarray | None = None,
                   normals: np.ndarray | None = None) -> None:
    """Write binary little-endian PLY, atomically: ``float x y z``, optional ``float nx ny nz`` and
    ``uchar red green blue`` (the layout DTU / Tanks and Temples tools and MeshLab read).

    Args:
        path: output path (folders are created).
        points: (N, 3) float32 (N may be 0).
        colors: optional (N, 3) uint8.
        normals: optional (N, 3) float32.
    """
    n = len(points)
    fields = [("x", "<f4"), ("y", "<f4"), ("z", "<f4")]
    if normals is not None:
        fields += [("nx", "<f4"), ("ny", "<f4"), ("nz", "<f4")]
    if colors is not None:
        fields += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
    rows = np.empty(n, dtype=fields)
    for j, a in enumerate("xyz"):
        rows[a] = points[:, j]
        if normals is not None:
            rows["n" + a] = normals[:, j]
    if colors is not None:
        for j, c in enumerate(("red", "green", "blue")):
            rows[c] = colors[:, j]
    types = {"<f4": "float", "u1": "uchar"}
    header = ["ply", "format binary_little_endian 1.0", "comment written by rmvsnet", f"element vertex {n}"]
    header += [f"property {types[t]} {name}" for name, t in fields] + ["end_header"]
    with atomic_path(path) as tmp, open(tmp, "wb") as f:
        f.write(("\n".join(header) + "\n").encode("ascii"))
        f.write(rows.tobytes())
