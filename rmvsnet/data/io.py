"""Readers and writers for the MVSNet file formats: ``cam.txt``, ``pair.txt``, PFM, images.

Every reader raises :class:`rmvsnet.errors.InputError` naming the file and what was expected;
every writer is atomic (temp file in the same folder + ``os.replace``), so an interrupted run
never leaves a half-written file behind.
"""

from __future__ import annotations

import contextlib
import math
import os
import re
import tempfile
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from PIL import Image, UnidentifiedImageError

from rmvsnet.errors import InputError

__all__ = [
    "CamFile",
    "atomic_path",
    "remove_orphan_temps",
    "prepare_output_folder",
    "read_pfm_shape",
    "read_cam",
    "write_cam",
    "read_pair",
    "write_pair",
    "read_pfm",
    "write_pfm",
    "read_image",
    "image_size",
    "write_image",
    "write_text",
]


def _process_umask() -> int:
    """The process umask, read without changing it where the OS allows (Linux), else briefly set."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("Umask:"):
                return int(line.split()[1], 8)
    except (OSError, ValueError):
        pass
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


_FILE_MODE = 0o666 & ~_process_umask()  # what open(path, "w") would give; mkstemp alone gives 0o600


def _temp_pattern(name: str, suffix: str) -> re.Pattern:
    return re.compile(rf"\.{re.escape(name)}\.(\d+)-[A-Za-z0-9_]+{re.escape(suffix)}")


def _pid_alive(pid: int) -> bool:
    if os.name != "posix":  # os.kill(pid, 0) would terminate the process on Windows
        return True
    if pid == os.getpid():
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # alive, another user's
        return True
    except OSError:
        return True
    return True


def _remove_orphans(folder: Path, pattern: re.Pattern) -> list[Path]:
    removed = []
    try:
        entries = list(os.scandir(folder))
    except OSError:
        return removed
    for entry in entries:
        m = pattern.fullmatch(entry.name)
        if m and not _pid_alive(int(m.group(1))):
            try:
                os.unlink(entry.path)
                removed.append(Path(entry.path))
            except OSError:  # gone already, or not ours to remove: tolerate
                pass
    return removed


def remove_orphan_temps(folder: str | os.PathLike, recursive: bool = False) -> list[Path]:
    """Delete the temp files that :func:`atomic_path` writers left behind when they were killed.

    A temp file is named ``.{target name}.{pid}-{random}{suffix}`` (hidden, beside its target); it is
    an orphan when process ``pid`` no longer runs (a SIGKILL or power loss mid-write). Temp files of
    running processes are left alone, so concurrent runs are safe. On non-POSIX systems nothing is
    removed. :func:`atomic_path` already removes the orphans of the file it is about to write, so a
    re-run that rewrites the interrupted file cleans up by itself; call this for a whole output
    folder.

    Returns:
        the paths removed.

    Example:
        >>> import tempfile, pathlib
        >>> d = pathlib.Path(tempfile.mkdtemp())
        >>> _ = (d / ".x.pfm.999999999-abc.pfm").write_bytes(b"Pf")  # pid 999999999 does not exist
        >>> [p.name for p in remove_orphan_temps(d)], sorted(d.iterdir())
        (['.x.pfm.999999999-abc.pfm'], [])
    """
    folder = Path(folder)
    pattern = re.compile(r"\..+\.(\d+)-[A-Za-z0-9_]+(\.[A-Za-z0-9_]+)?")
    removed = _remove_orphans(folder, pattern)
    if recursive:
        try:
            subdirs = [Path(e.path) for e in os.scandir(folder) if e.is_dir(follow_symlinks=False)]
        except OSError:
            subdirs = []
        for sub in subdirs:
            removed += remove_orphan_temps(sub, recursive=True)
    return removed


def prepare_output_folder(folder: str | os.PathLike) -> Path:
    """Create ``folder`` (and parents) for a run's outputs, check that it can be written, and remove
    the orphan temp files of killed earlier runs (:func:`remove_orphan_temps`, whole tree). Call it
    before computing anything, so an unwritable output fails at once, not after the first view.

    Raises:
        InputError: a parent is a file, or the folder cannot be created or written.

    Example:
        >>> import tempfile, pathlib
        >>> d = prepare_output_folder(pathlib.Path(tempfile.mkdtemp()) / "out" / "depths")
        >>> d.is_dir()
        True
    """
    folder = Path(folder)
    if folder.exists() and not folder.is_dir():
        raise InputError("is a file; expected an output folder", folder)
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except (FileExistsError, NotADirectoryError):
        raise InputError("a parent of this output folder is a file; expected a folder", folder) from None
    except OSError as e:
        raise InputError(f"cannot create the output folder ({e.strerror or e.__class__.__name__})", folder) from None
    try:  # os.access is wrong for root and some network file systems: try for real
        fd, probe = tempfile.mkstemp(prefix=f".write-test.{os.getpid()}-", suffix=".tmp", dir=folder)
        os.close(fd)
        os.unlink(probe)
    except OSError as e:
        raise InputError(f"cannot write here ({e.strerror or e.__class__.__name__}); expected a writable output "
                         "folder", folder) from None
    remove_orphan_temps(folder, recursive=True)
    return folder


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike, suffix: str | None = None) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; on success it is renamed onto ``path``.

    The temp file is hidden and names its writer, ``.{name}.{pid}-{random}{suffix}`` (the suffix is
    ``path``'s unless given, so format-by-suffix writers such as Open3D keep working). A reader
    therefore sees either the old file, no file or the complete new one, never a partial one. If the
    body raises, the temp file is removed; only a SIGKILL (or power loss) mid-write can leave one
    behind, and the next write of the same file removes it (:func:`remove_orphan_temps`). The new
    file gets the usual permissions (0o666 minus the umask), not mkstemp's 0o600.

    Raises:
        InputError: the folder cannot be created or written, or ``path`` is a directory.
        OSError: writing failed (a full disk, a quota); its ``filename`` is ``path``, so the error line
            names the file being written, not the temp file or none.

    Example:
        >>> import tempfile, pathlib
        >>> d = pathlib.Path(tempfile.mkdtemp())
        >>> with atomic_path(d / "x.txt") as tmp:
        ...     _ = tmp.write_text("hi")
        >>> (d / "x.txt").read_text(), sorted(p.name for p in d.iterdir())
        ('hi', ['x.txt'])
    """
    path = Path(path)
    suffix = suffix or path.suffix or ".tmp"
    if path.is_dir():
        raise InputError("is a directory; expected a file path to write", path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
    except (FileExistsError, NotADirectoryError):
        raise InputError("a parent of this output path is a file; expected a folder", path) from None
    except OSError as e:
        raise InputError(f"cannot create the output folder ({e.strerror or e.__class__.__name__})", path) from None
    _remove_orphans(path.parent, _temp_pattern(path.name, suffix))
    try:
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.{os.getpid()}-", suffix=suffix, dir=path.parent)
    except OSError as e:
        raise InputError(f"cannot write here ({e.strerror or e.__class__.__name__}); expected a writable output "
                         "folder", path) from None
    os.close(fd)
    tmp = Path(tmp)
    try:
        yield tmp
        if tmp.exists():
            os.chmod(tmp, _FILE_MODE)
        try:
            os.replace(tmp, path)
        except IsADirectoryError:
            raise InputError("is a directory; expected a file path to write", path) from None
    except OSError as e:
        # a failed write (a full disk, a quota) carries no file name, or the hidden temp file's: name the target
        if e.errno is None or e.filename not in (None, str(tmp), tmp):
            raise
        raise type(e)(e.errno, e.strerror or os.strerror(e.errno), str(path)) from None
    finally:
        if tmp.exists():
            tmp.unlink()


def write_text(path: str | os.PathLike, text: str) -> None:
    """Write text atomically."""
    with atomic_path(path) as tmp:
        tmp.write_text(text)


def _read_text(path: str | os.PathLike, what: str) -> str:
    with open_binary(path, what) as f:
        try:
            raw = f.read()
        except OSError as e:
            raise InputError(f"cannot read ({e.strerror or e.__class__.__name__}); expected {what}", path) from None
    try:
        return raw.decode("utf-8-sig")  # -sig: a byte-order mark (Windows editors write one) is not text
    except UnicodeDecodeError as e:
        raise InputError(f"not a text file (undecodable byte at offset {e.start}); expected {what}", path) from None


# ----------------------------------------------------------------------------- cam.txt


@dataclass
class CamFile:
    """Contents of an MVSNet ``cam.txt``.

    ``extrinsic`` is the 4×4 world→camera matrix, ``intrinsic`` the 3×3 K (at the resolution of the
    image it belongs to). ``depth_max`` is always filled in on reading: given directly, or as
    ``depth_min + depth_interval·(depth_num − 1)`` when only an interval and count are known.
    """

    extrinsic: np.ndarray
    intrinsic: np.ndarray
    depth_min: float
    depth_interval: float | None = None
    depth_num: int | None = None
    depth_max: float | None = None
    extra: dict = field(default_factory=dict)

    def depth_range(self, num_depth: int | None = None) -> tuple[float, float]:
        """(d_min, d_max); when the file gives only ``DEPTH_MIN DEPTH_INTERVAL``, d_max follows from
        ``num_depth`` planes (the MVSNet convention: d_max = d_min + interval·(D − 1))."""
        if self.depth_max is not None:
            return self.depth_min, self.depth_max
        if self.depth_interval is not None and num_depth is not None:
            return self.depth_min, self.depth_min + self.depth_interval * (num_depth - 1)
        raise InputError("the depth line gives DEPTH_MIN DEPTH_INTERVAL but no DEPTH_NUM; pass the number of "
                         "depth planes (--num-depth)")


def _parse_floats(tokens: list[str], path, what: str) -> list[float]:
    try:
        vals = [float(t) for t in tokens]
    except ValueError:
        raise InputError(f"non-numeric value in {what}: {' '.join(tokens)[:80]!r}", path) from None
    if not all(math.isfinite(v) for v in vals):
        raise InputError(f"non-finite value in {what}: {' '.join(tokens)[:80]!r}", path)
    return vals


def read_cam(path: str | os.PathLike, validate: bool = True) -> CamFile:
    """Read an MVSNet ``cam.txt``.

    Layout: ``extrinsic`` + 4 rows, ``intrinsic`` + 3 rows, then a depth line with 1–4 numbers
    ``DEPTH_MIN DEPTH_INTERVAL [DEPTH_NUM [DEPTH_MAX]]``; the PatchmatchNet/IterMVS form
    ``DEPTH_MIN DEPTH_MAX`` is recognised when the second number exceeds the first.

    With ``validate``: the rotation must be orthonormal with det +1, focal lengths > 0, and the
    depth range must satisfy 0 < d_min < d_max (when a depth line is present).
    """
    text = _read_text(path, "an MVSNet cam.txt (extrinsic 4x4, intrinsic 3x3, depth line)")
    lines = [ln.strip() for ln in text.splitlines()]
    lines = [ln for ln in lines if ln and not ln.startswith("#")]
    heads = {name: [i for i, ln in enumerate(lines) if ln.lower() == name] for name in ("extrinsic", "intrinsic")}
    for name, found in heads.items():
        if not found:
            raise InputError(f"missing '{name}' header; expected an MVSNet cam.txt (extrinsic 4x4, intrinsic 3x3, "
                             "depth line)", path)
        if len(found) > 1:
            raise InputError(f"'{name}' header appears {len(found)} times; expected it once", path)
    ie, ii = heads["extrinsic"][0], heads["intrinsic"][0]

    def rows(start: int, n: int) -> list[str]:  # up to n lines after a header, stopping at the other header
        out = []
        for ln in lines[start + 1 : start + 1 + n]:
            if ln.lower() in heads:
                break
            out.append(ln)
        return out

    ext_rows, int_rows = rows(ie, 4), rows(ii, 3)
    ext = [_parse_floats(r.split(), path, "extrinsic") for r in ext_rows]
    intr = [_parse_floats(r.split(), path, "intrinsic") for r in int_rows]
    if len(ext) != 4 or any(len(r) != 4 for r in ext):
        raise InputError(f"extrinsic has {len(ext)} rows of {[len(r) for r in ext]} numbers; expected 4 rows of 4 "
                         "numbers (world->camera)", path)
    if len(intr) != 3 or any(len(r) != 3 for r in intr):
        raise InputError(f"intrinsic has {len(intr)} rows of {[len(r) for r in intr]} numbers; expected 3 rows of 3 "
                         "numbers (K)", path)
    E = np.array(ext, dtype=np.float64)
    K = np.array(intr, dtype=np.float64)
    rest = lines[max(ie + 1 + len(ext_rows), ii + 1 + len(int_rows)) :]
    cam = CamFile(E, K, depth_min=0.0)
    if rest:
        vals = _parse_floats(rest[0].split(), path, "the depth line")
        if not 1 <= len(vals) <= 4:
            raise InputError(f"depth line holds {len(vals)} numbers; expected 1-4 "
                             "(DEPTH_MIN DEPTH_INTERVAL [DEPTH_NUM [DEPTH_MAX]])", path)
        cam.depth_min = vals[0]
        if len(vals) == 2 and vals[1] > vals[0]:
            cam.depth_max = vals[1]
        elif len(vals) >= 2:
            cam.depth_interval = vals[1]
            if len(vals) >= 3:
                if vals[2] != int(vals[2]) or vals[2] < 2:
                    raise InputError(f"DEPTH_NUM must be an integer >= 2, got {vals[2]}", path)
                cam.depth_num = int(vals[2])
            if len(vals) == 4:
                cam.depth_max = vals[3]
            elif cam.depth_num is not None:
                cam.depth_max = cam.depth_min + cam.depth_interval * (cam.depth_num - 1)
    if validate:
        validate_cam(cam, path, need_depth=False)
    return cam


def validate_cam(cam: CamFile, path=None, need_depth: bool = True) -> None:
    """Check a camera for the mistakes that otherwise surface as garbage deep in the pipeline."""
    if not (np.isfinite(cam.extrinsic).all() and np.isfinite(cam.intrinsic).all()):
        raise InputError("non-finite value in the extrinsic or intrinsic matrix", path)
    R = cam.extrinsic[:3, :3]
    with np.errstate(over="ignore", invalid="ignore"):  # huge entries: R @ R.T overflows, and is not I
        orthonormal = np.allclose(R @ R.T, np.eye(3), atol=1e-3)
    if not orthonormal or np.linalg.det(R) < 0:
        raise InputError("extrinsic rotation is not orthonormal with det +1; expected a world->camera [R|t]", path)
    if not np.allclose(cam.extrinsic[3], [0, 0, 0, 1], atol=1e-6):
        raise InputError("extrinsic last row must be 0 0 0 1", path)
    K = cam.intrinsic
    if K[0, 0] <= 0 or K[1, 1] <= 0:
        raise InputError(f"focal lengths must be > 0, got fx={K[0, 0]}, fy={K[1, 1]}", path)
    if not np.allclose(K[2], [0, 0, 1], atol=1e-6):
        raise InputError("intrinsic last row must be 0 0 1", path)
    has_line = cam.depth_min != 0 or cam.depth_max is not None or cam.depth_interval is not None
    if need_depth and not has_line:
        raise InputError("no depth line; expected DEPTH_MIN DEPTH_INTERVAL [DEPTH_NUM [DEPTH_MAX]] "
                         "or DEPTH_MIN DEPTH_MAX after the intrinsics", path)
    if has_line:
        dmax = cam.depth_max
        if not (cam.depth_min > 0 and math.isfinite(cam.depth_min)) or (
                dmax is not None and not (dmax > cam.depth_min and math.isfinite(dmax))):
            raise InputError(f"depth range must satisfy 0 < d_min < d_max (finite), got {cam.depth_min} .. {dmax}",
                             path)
        if cam.depth_interval is not None and not (cam.depth_interval > 0 and math.isfinite(cam.depth_interval)):
            raise InputError(f"DEPTH_INTERVAL must be > 0, got {cam.depth_interval}", path)
        if need_depth and dmax is None and cam.depth_interval is None:
            raise InputError(f"the depth line gives only DEPTH_MIN ({cam.depth_min}); expected DEPTH_MIN "
                             "DEPTH_INTERVAL [DEPTH_NUM [DEPTH_MAX]] or DEPTH_MIN DEPTH_MAX", path)


def write_cam(path: str | os.PathLike, cam: CamFile) -> None:
    """Write an MVSNet ``cam.txt`` (depth line ``DEPTH_MIN DEPTH_INTERVAL DEPTH_NUM DEPTH_MAX`` as far
    as known)."""
    out = ["extrinsic"]
    out += [" ".join(repr(float(v)) for v in row) for row in cam.extrinsic]  # repr: exact round trip
    out += ["", "intrinsic"]
    out += [" ".join(repr(float(v)) for v in row) for row in cam.intrinsic]
    out.append("")
    vals = [cam.depth_min]
    if cam.depth_interval is not None:
        vals.append(cam.depth_interval)
        if cam.depth_num is not None:
            vals.append(cam.depth_num)
            if cam.depth_max is not None:
                vals.append(cam.depth_max)
    elif cam.depth_max is not None:
        vals.append(cam.depth_max)
    out.append(" ".join(str(v) if isinstance(v, int) else repr(float(v)) for v in vals))
    write_text(path, "\n".join(out) + "\n")


# ----------------------------------------------------------------------------- pair.txt


def read_pair(path: str | os.PathLike) -> dict[int, list[tuple[int, float]]]:
    """Read ``pair.txt``: N, then per view its id and ``K id score id score …``.

    Returns:
        {ref_id: [(src_id, score), …]} in file order (best first).
    """
    text = _read_text(path, "pair.txt (N, then per view: id, K id score ...)")
    tok = text.split()
    if not tok:
        raise InputError("empty file; expected N followed by N view entries", path)
    pos = 0

    def nxt(what: str) -> str:
        nonlocal pos
        if pos >= len(tok):
            raise InputError(f"truncated: expected {what} at token {pos + 1}", path)
        pos += 1
        return tok[pos - 1]

    def as_int(s: str, what: str) -> int:
        try:
            v = int(s)
        except ValueError:
            raise InputError(f"expected an integer {what}, got {s!r}", path) from None
        if v < 0:
            raise InputError(f"expected a non-negative {what}, got {v}", path)
        return v

    n = as_int(nxt("the number of views"), "number of views")
    if n == 0:
        raise InputError("declares 0 views; expected at least one", path)
    pairs: dict[int, list[tuple[int, float]]] = {}
    for i in range(n):
        if pos >= len(tok):
            raise InputError(f"truncated: declares {n} views but holds {i} view entries; check N or the entries",
                             path)
        ref = as_int(nxt("a view id"), "view id")
        if ref in pairs:
            raise InputError(f"view {ref} listed twice", path)
        k = as_int(nxt(f"the source count of view {ref}"), f"source count of view {ref}")
        if 2 * k > len(tok) - pos:
            left = (len(tok) - pos) // 2
            raise InputError(f"truncated: view {ref} declares {k} sources but only {left} id/score pairs follow; "
                             "expected K id score id score ...", path)
        srcs = []
        for _ in range(k):
            s = as_int(nxt(f"a source id of view {ref}"), f"source id of view {ref}")
            sc = nxt(f"a score of view {ref}")
            try:
                score = float(sc)
            except ValueError:
                raise InputError(f"expected a numeric score for view {ref}, got {sc!r}", path) from None
            if not math.isfinite(score):
                raise InputError(f"non-finite score for view {ref}", path)
            if s == ref:
                raise InputError(f"view {ref} lists itself as a source", path)
            if any(s == t for t, _ in srcs):
                raise InputError(f"view {ref} lists source view {s} twice", path)
            srcs.append((s, score))
        pairs[ref] = srcs
    if pos != len(tok):
        raise InputError(f"{len(tok) - pos} unexpected tokens after {n} view entries; check the count N", path)
    return pairs


def write_pair(path: str | os.PathLike, pairs: dict[int, list[tuple[int, float]]]) -> None:
    """Write ``pair.txt`` (inverse of :func:`read_pair`)."""
    out = [str(len(pairs))]
    for ref, srcs in pairs.items():
        out.append(str(ref))
        out.append(" ".join([str(len(srcs))] + [f"{s} {sc:.6g}" for s, sc in srcs]))
    write_text(path, "\n".join(out) + "\n")


# ----------------------------------------------------------------------------- PFM


_PFM_HEADER_MAX = 256  # bytes; a real header is ~20


def _pfm_header(f, path) -> tuple[int, int, int, float, int]:
    """Parse the three header lines of an open PFM: (W, H, C, scale, header bytes)."""
    header = f.readline(_PFM_HEADER_MAX).rstrip()
    dims = f.readline(_PFM_HEADER_MAX)
    scale_line = f.readline(_PFM_HEADER_MAX)
    if header not in (b"Pf", b"PF"):
        raise InputError(f"bad PFM header {header[:10]!r}; expected 'Pf' (1 channel) or 'PF' (3 channels)", path)
    m = re.fullmatch(rb"[ \t]*(\d{1,9})[ \t]+(\d{1,9})[ \t]*\r?\n", dims)
    if not m:
        raise InputError(f"bad PFM size line {dims[:30]!r}; expected 'W H'", path)
    w, h = int(m.group(1)), int(m.group(2))
    if w == 0 or h == 0:
        raise InputError(f"PFM size is {w}x{h}; expected a positive width and height", path)
    try:
        scale = float(scale_line)
    except ValueError:
        raise InputError(f"bad PFM scale line {scale_line[:30]!r}; expected a number (negative = little-endian)",
                         path) from None
    if scale == 0 or not math.isfinite(scale):
        raise InputError("bad PFM scale 0 or non-finite; expected a negative (little-endian) or positive value", path)
    return w, h, 3 if header == b"PF" else 1, scale, f.tell()


def open_binary(path: str | os.PathLike, what: str):
    """``open(path, "rb")``, with a missing, directory, unreadable or failing file as one
    :class:`InputError` naming it and ``what`` was expected."""
    try:
        return open(path, "rb")
    except FileNotFoundError:
        raise InputError(f"file not found; expected {what}", path) from None
    except IsADirectoryError:
        raise InputError(f"is a directory; expected {what}", path) from None
    except PermissionError:
        raise InputError(f"permission denied; expected a readable {what}", path) from None
    except OSError as e:
        raise InputError(f"cannot read ({e.strerror or e.__class__.__name__}); expected {what}", path) from None


def read_pfm_shape(path: str | os.PathLike) -> tuple[int, int, int]:
    """(H, W, C) of a PFM from its header, checking that the file holds all its data (no pixel read).

    Example:
        >>> import tempfile, pathlib
        >>> p = pathlib.Path(tempfile.mkdtemp()) / "d.pfm"
        >>> write_pfm(p, np.zeros((3, 5), np.float32)); read_pfm_shape(p)
        (3, 5, 1)
    """
    with open_binary(path, "a PFM") as f:
        w, h, c, _, start = _pfm_header(f, path)
        size = os.fstat(f.fileno()).st_size
    need = w * h * c * 4
    if size - start < need:
        raise InputError(f"truncated PFM: {size - start} data bytes, expected {need} for {w}x{h}x{c}", path)
    return h, w, c


def read_pfm(path: str | os.PathLike) -> np.ndarray:
    """Read a PFM: (H, W) float32 for ``Pf`` or (H, W, 3) for ``PF``, rows top-to-bottom.

    Values are returned as stored, NaN and inf included (ground-truth readers treat them as "no
    depth"). Raises :class:`InputError` for a bad header, a zero size or missing data.
    """
    with open_binary(path, "a PFM") as f:
        try:
            w, h, c, scale, start = _pfm_header(f, path)
            need = w * h * c * 4
            have = os.fstat(f.fileno()).st_size - start
            if have < need:  # before reading: a corrupt size line must not allocate gigabytes
                raise InputError(f"truncated PFM: {have} data bytes, expected {need} for {w}x{h}x{c}", path)
            data = f.read(need)
        except OSError as e:
            raise InputError(f"cannot read ({e.strerror or e.__class__.__name__}); expected a PFM", path) from None
    if len(data) < need:
        raise InputError(f"truncated PFM: {len(data)} data bytes, expected {need} for {w}x{h}x{c}", path)
    arr = np.frombuffer(data, dtype="<f4" if scale < 0 else ">f4").reshape(h, w, c)
    arr = np.flipud(arr).astype(np.float32)
    return arr[..., 0].copy() if c == 1 else arr.copy()


def write_pfm(path: str | os.PathLike, array: np.ndarray) -> None:
    """Write (H, W) or (H, W, 3) float32 as little-endian PFM, atomically."""
    a = np.asarray(array, dtype=np.float32)
    if a.ndim == 3 and a.shape[2] == 1:
        a = a[..., 0]
    if a.ndim not in (2, 3) or (a.ndim == 3 and a.shape[2] != 3):
        raise ValueError(f"PFM needs (H, W) or (H, W, 3), got {a.shape}")
    header = b"PF\n" if a.ndim == 3 else b"Pf\n"
    h, w = a.shape[:2]
    body = np.flipud(a).astype("<f4").tobytes()
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as f:
            f.write(header + f"{w} {h}\n".encode() + b"-1\n" + body)


# ----------------------------------------------------------------------------- images


#: Pillow modes read through ``Image.convert("RGB")`` (8 bits per channel; alpha is dropped, not composited)
_MODES_8BIT = ("1", "L", "P", "PA", "LA", "La", "RGB", "RGBA", "RGBa", "RGBX", "CMYK", "YCbCr", "LAB", "HSV")
#: Pillow's 16-bit grayscale modes (the value range is 0..65535)
_MODES_16BIT = ("I;16", "I;16L", "I;16B", "I;16N")
_IMAGE_WHAT = "a PNG, JPEG, TIFF or BMP image"


def _check_mode(im: Image.Image, path) -> None:
    if im.mode not in _MODES_8BIT + _MODES_16BIT + ("I", "F"):
        raise InputError(f"unsupported image mode {im.mode!r}; expected 8/16-bit gray, gray+alpha, palette, RGB, "
                         "RGBA or CMYK (or 32-bit float gray in [0, 1])", path)


def _image_rgb(im: Image.Image, path) -> np.ndarray:
    """(H, W, 3) float32 in [0, 1] from a loaded Pillow image of any supported mode (:func:`read_image`)."""
    _check_mode(im, path)
    if im.mode in _MODES_8BIT:
        return np.asarray(im.convert("RGB"), dtype=np.float32) / 255.0
    gray = np.asarray(im)
    if im.mode in _MODES_16BIT:
        gray = gray.astype(np.float32) / 65535.0
    elif im.mode == "I":  # 32-bit integers: how Pillow holds 16-bit data from some files
        lo, hi = (int(gray.min()), int(gray.max())) if gray.size else (0, 0)
        if lo < 0 or hi > 65535:
            raise InputError(f"32-bit integer image with values {lo}..{hi}; expected 16-bit values 0..65535 (or an "
                             "8/16-bit image)", path)
        gray = gray.astype(np.float32) / 65535.0
    else:  # "F": 32-bit float
        gray = gray.astype(np.float32)
        if gray.size and not (np.isfinite(gray).all() and gray.min() >= 0 and gray.max() <= 1):
            raise InputError(f"float image with values {np.nanmin(gray):g}..{np.nanmax(gray):g} (or non-finite); "
                             "expected finite values in [0, 1]", path)
    return np.repeat(gray[..., None], 3, axis=2)


def read_image(path: str | os.PathLike) -> np.ndarray:
    """Read an image as (H, W, 3) float32 in [0, 1], whatever its mode.

    8-bit modes (gray, 1-bit, palette, RGB, CMYK, ...) are converted to RGB by Pillow and divided by
    255; an alpha channel (RGBA, gray+alpha, palette with transparency) is dropped, the colour taken as
    stored, not composited on a background. 16-bit grayscale is divided by 65535; 16-bit RGB(A) files
    reach us as 8 bits per channel (Pillow decodes them so), which loses at most 1/255. A float TIFF
    must hold values in [0, 1]. Any other mode is refused with a message naming the file and mode.

    Example:
        >>> import tempfile, pathlib
        >>> p = pathlib.Path(tempfile.mkdtemp()) / "g16.png"
        >>> Image.fromarray(np.full((2, 3), 32768, np.uint16)).save(p)  # 16-bit gray, half way up
        >>> read_image(p)[0, 0].round(4).tolist()
        [0.5, 0.5, 0.5]
    """
    try:
        with Image.open(path) as im:
            im.load()
            return _image_rgb(im, path)
    except FileNotFoundError:
        raise InputError(f"file not found; expected {_IMAGE_WHAT}", path) from None
    except IsADirectoryError:
        raise InputError(f"is a directory; expected {_IMAGE_WHAT}", path) from None
    except PermissionError:
        raise InputError(f"permission denied; expected a readable {_IMAGE_WHAT}", path) from None
    except (UnidentifiedImageError, OSError, SyntaxError, ValueError, Image.DecompressionBombError) as e:
        if isinstance(e, InputError):
            raise
        raise InputError(f"unreadable or truncated image ({e.__class__.__name__}); expected {_IMAGE_WHAT}",
                         path) from None


def image_size(path: str | os.PathLike, decode: bool = True) -> tuple[int, int]:
    """(W, H) of an image; with ``decode`` the whole file is decoded and its mode checked, so a
    truncated, corrupt or unsupported file fails here (validation) rather than later.

    Example:
        >>> import tempfile, pathlib
        >>> p = pathlib.Path(tempfile.mkdtemp()) / "a.png"
        >>> write_image(p, np.zeros((3, 5, 3))); image_size(p)
        (5, 3)
    """
    try:
        with Image.open(path) as im:
            if decode:
                im.load()
                if im.mode in ("I", "F"):  # accepted by value range: check the values
                    _image_rgb(im, path)
                else:
                    _check_mode(im, path)
            return im.size
    except FileNotFoundError:
        raise InputError(f"file not found; expected {_IMAGE_WHAT}", path) from None
    except IsADirectoryError:
        raise InputError(f"is a directory; expected {_IMAGE_WHAT}", path) from None
    except PermissionError:
        raise InputError(f"permission denied; expected a readable {_IMAGE_WHAT}", path) from None
    except (UnidentifiedImageError, OSError, SyntaxError, ValueError, Image.DecompressionBombError) as e:
        if isinstance(e, InputError):
            raise
        raise InputError(f"unreadable or truncated image ({e.__class__.__name__}); expected {_IMAGE_WHAT}",
                         path) from None


def write_image(path: str | os.PathLike, image: np.ndarray, quality: int = 95) -> None:
    """Write (H, W, 3) or (H, W) float in [0, 1] or uint8, atomically (format from the suffix)."""
    a = np.asarray(image)
    if a.dtype != np.uint8:
        a = (np.clip(a, 0, 1) * 255 + 0.5).astype(np.uint8)
    im = Image.fromarray(a)
    with atomic_path(path) as tmp:
        fmt = {".jpg": "JPEG", ".jpeg": "JPEG"}.get(Path(path).suffix.lower(), "PNG")
        im.save(tmp, format=fmt, **({"quality": quality} if fmt == "JPEG" else {}))


