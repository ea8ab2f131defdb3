"""Readers for the files of the official point-cloud benchmarks: DTU (observation masks and ground
planes as MATLAB ``.mat``), Tanks and Temples (trajectory ``.log``, alignment ``_trans.txt``, crop volume
``.json``, frame mapping) and ETH3D (MeshLab project ``.mlp`` listing the laser scans and their poses).

Each reader checks what it reads and raises a one-line :class:`~rmvsnet.errors.InputError` naming the
file and what was expected. Point clouds (``.ply``) are located here but read by the pipeline.

Layouts (as the benchmarks distribute them):
    * DTU, under the evaluation root: ``Points/stl/stl{scan:03d}_total.ply`` (ground truth),
      ``ObsMask/ObsMask{scan}_10.mat`` (``ObsMask`` boolean voxel grid, ``BB`` 2×3 bounding box: min row then
      max row, ``Res`` voxel size, mm), ``ObsMask/Plane{scan}.mat`` (``P``: plane 4-vector).
    * Tanks and Temples, one folder per scene NAME: ``NAME.ply``, ``NAME.json``, ``NAME_trans.txt``,
      ``NAME_COLMAP_SfM.log`` and optionally ``NAME_mapping_reference.txt``.
    * ETH3D: ``dslr_scan_eval/scan_alignment.mlp`` whose ``MLMesh`` entries name scan PLYs (relative to
      the project file) with their ``MLMatrix44`` (row-major, scan → global).
"""

from __future__ import annotations

import json
import os
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from rmvsnet.errors import InputError

__all__ = [
    "ObservationMask", "read_dtu_obsmask", "read_dtu_plane", "DTUFiles", "dtu_files",
    "read_trajectory_log", "read_alignment", "CropVolume", "read_crop_volume", "read_frame_mapping",
    "TanksFiles", "tanks_files", "read_meshlab_project", "eth3d_project",
]


def _exists(path: Path, what: str) -> Path:
    if not path.exists():
        raise InputError(f"file not found; expected {what}", path)
    if path.is_dir():
        raise InputError(f"is a directory; expected {what}", path)
    return path


def _text(path: Path, what: str) -> str:
    """The file's text; a UTF-8 byte-order mark at its start (Windows editors write one) is dropped."""
    return _exists(path, what).read_text(encoding="utf-8-sig", errors="replace")


def _loadmat(path: Path, what: str) -> dict:
    _exists(path, what)
    try:
        from scipy.io import loadmat
    except ImportError:  # pragma: no cover - scipy ships with the pointcloud extra
        raise InputError("reading MATLAB files needs scipy (pip install scipy)", path) from None
    try:
        return loadmat(str(path))
    except NotImplementedError:
        raise InputError(f"MATLAB v7.3 (HDF5) file; expected {what} saved as a v5 .mat", path) from None
    except Exception as e:  # scipy raises ValueError/TypeError/OSError on junk
        raise InputError(f"not a readable .mat file ({type(e).__name__}: {e}); expected {what}", path) from None


@dataclass(frozen=True)
class ObservationMask:
    """DTU's observation mask: ``mask[i, j, k]`` is the voxel whose centre is ``bb[0] + (i, j, k) · res``
    (mm); ``bb`` is (2, 3), min corner then max corner."""

    mask: np.ndarray  # (X, Y, Z) bool
    bb: np.ndarray  # (2, 3) float64
    res: float


def read_dtu_obsmask(path: str | os.PathLike) -> ObservationMask:
    """Read ``ObsMask{scan}_10.mat`` (variables ``ObsMask``, ``BB``, ``Res``).

    Example:
        >>> import tempfile, scipy.io
        >>> f = Path(tempfile.mkdtemp()) / "ObsMask1_10.mat"
        >>> scipy.io.savemat(f, {"ObsMask": np.ones((2, 3, 4), bool), "BB": [[0, 0, 0], [1, 2, 3]], "Res": 0.5})
        >>> m = read_dtu_obsmask(f); m.mask.shape, m.bb.tolist(), m.res
        ((2, 3, 4), [[0.0, 0.0, 0.0], [1.0, 2.0, 3.0]], 0.5)
    """
    path = Path(path)
    what = "a DTU observation mask with ObsMask (3-D boolean), BB (2x3) and Res"
    d = _loadmat(path, what)
    missing = [k for k in ("ObsMask", "BB", "Res") if k not in d]
    if missing:
        raise InputError(f"missing variable(s) {', '.join(missing)}; expected {what}", path)
    mask = np.asarray(d["ObsMask"])
    if mask.ndim != 3 or mask.size == 0:
        raise InputError(f"ObsMask has shape {mask.shape}; expected {what}", path)
    bb = np.asarray(d["BB"], dtype=np.float64)
    if bb.shape != (2, 3) or not np.isfinite(bb).all() or not (bb[1] > bb[0]).all():
        raise InputError(f"BB is {bb.tolist() if bb.size <= 6 else bb.shape}; expected a 2x3 box, min row then "
                         "max row", path)
    res = np.asarray(d["Res"], dtype=np.float64).ravel()
    if res.size != 1 or not (np.isfinite(res[0]) and res[0] > 0):
        raise InputError(f"Res is {res.tolist()}; expected one positive voxel size", path)
    return ObservationMask(mask != 0, bb, float(res[0]))


def read_dtu_plane(path: str | os.PathLike) -> np.ndarray:
    """Read ``Plane{scan}.mat``: ``P``, the ground plane as a 4-vector (a, b, c, d): ``[x y z 1] · P``.

    Example:
        >>> import tempfile, scipy.io
        >>> f = Path(tempfile.mkdtemp()) / "Plane1.mat"
        >>> scipy.io.savemat(f, {"P": np.array([[0.0], [0], [1], [-5]])})
        >>> read_dtu_plane(f).tolist()
        [0.0, 0.0, 1.0, -5.0]
    """
    path = Path(path)
    what = "a DTU ground plane P (4 numbers)"
    d = _loadmat(path, what)
    if "P" not in d:
        raise InputError(f"missing variable P; expected {what}", path)
    p = np.asarray(d["P"], dtype=np.float64).ravel()
    if p.size != 4 or not np.isfinite(p).all() or not np.linalg.norm(p[:3]) > 0:
        raise InputError(f"P holds {p.size} value(s) {p.tolist()[:6]}; expected {what} with a nonzero normal", path)
    return p


@dataclass(frozen=True)
class DTUFiles:
    gt: Path  # Points/stl/stl{scan:03d}_total.ply
    obsmask: Path  # ObsMask/ObsMask{scan}_10.mat
    plane: Path  # ObsMask/Plane{scan}.mat


def dtu_files(root: str | os.PathLike, scan: int) -> DTUFiles:
    """The evaluation files of DTU scan ``scan`` under the evaluation root (the folder holding ``Points/``
    and ``ObsMask/``), each checked to exist."""
    root = Path(root)
    if not root.is_dir():
        raise InputError("DTU evaluation folder not found; expected the folder holding Points/stl and ObsMask", root)
    if not (isinstance(scan, int) and scan >= 0):
        raise InputError(f"DTU scan number must be a non-negative integer, got {scan!r}")
    files = DTUFiles(root / "Points" / "stl" / f"stl{scan:03d}_total.ply",
                     root / "ObsMask" / f"ObsMask{scan}_10.mat",
                     root / "ObsMask" / f"Plane{scan}.mat")
    _exists(files.gt, f"DTU's ground-truth points of scan {scan}")
    _exists(files.obsmask, f"DTU's observation mask of scan {scan}")
    _exists(files.plane, f"DTU's ground plane of scan {scan}")
    return files


def read_trajectory_log(path: str | os.PathLike) -> np.ndarray:
    """Read a trajectory ``.log`` (Tanks and Temples / Open3D): per camera one line of three integers
    (ids and frame), then the 4×4 camera-to-world pose in four lines.

    Returns:
        (N, 4, 4) float64 poses in file order.

    Example:
        >>> import tempfile
        >>> f = Path(tempfile.mkdtemp()) / "t.log"
        >>> _ = f.write_text("0 0 0\\n1 0 0 2\\n0 1 0 3\\n0 0 1 4\\n0 0 0 1\\n")
        >>> read_trajectory_log(f)[:, :3, 3].tolist()
        [[2.0, 3.0, 4.0]]
    """
    path = Path(path)
    what = "a trajectory .log (per camera: a line of 3 integers, then 4 lines of a 4x4 camera-to-world pose)"
    lines = [ln.split() for ln in _text(path, what).splitlines() if ln.strip()]
    if not lines or len(lines) % 5:
        raise InputError(f"{len(lines)} non-empty lines, not a multiple of 5; expected {what}", path)
    poses = np.empty((len(lines) // 5, 4, 4))
    for c in range(len(poses)):
        head, rows = lines[5 * c], lines[5 * c + 1 : 5 * c + 5]
        try:
            [int(x) for x in head]
            m = np.array([[float(x) for x in r] for r in rows])
        except ValueError:
            raise InputError(f"camera {c} (line {5 * c + 1}) is not numeric; expected {what}", path) from None
        if len(head) != 3 or m.shape != (4, 4) or not np.isfinite(m).all():
            raise InputError(f"camera {c} (line {5 * c + 1}) is malformed; expected {what}", path)
        poses[c] = m
    return poses


def _matrix4(path: Path, text: str, what: str) -> np.ndarray:
    try:
        m = np.array([float(x) for x in text.split()])
    except ValueError:
        raise InputError(f"not numeric; expected {what}", path) from None
    if m.size != 16 or not np.isfinite(m).all():
        raise InputError(f"{m.size} numbers; expected {what}", path)
    m = m.reshape(4, 4)
    if not np.allclose(m[3], [0, 0, 0, 1], atol=1e-6):
        raise InputError(f"last row is {m[3].tolist()}; expected {what} ending in 0 0 0 1", path)
    return m


def read_alignment(path: str | os.PathLike) -> np.ndarray:
    """Read ``NAME_trans.txt``: the 4×4 transform (row-major, 16 numbers) from the scene's COLMAP frame
    to the ground truth's."""
    path = Path(path)
    what = "a 4x4 alignment matrix (16 numbers, row-major)"
    return _matrix4(path, _text(path, what), what)


_AXES = {"X": 0, "Y": 1, "Z": 2}


@dataclass(frozen=True)
class CropVolume:
    """Open3D's ``SelectionPolygonVolume``: points whose coordinate on ``axis`` lies in
    [``axis_min``, ``axis_max``] and whose other two coordinates (in increasing axis order) lie inside
    ``polygon`` (K, 2)."""

    axis: int
    axis_min: float
    axis_max: float
    polygon: np.ndarray  # (K, 2)


def read_crop_volume(path: str | os.PathLike) -> CropVolume:
    """Read a crop ``.json`` (``class_name`` SelectionPolygonVolume, ``orthogonal_axis`` X/Y/Z,
    ``axis_min``, ``axis_max``, ``bounding_polygon`` of 3-D points).

    Example:
        >>> import tempfile
        >>> f = Path(tempfile.mkdtemp()) / "c.json"
        >>> _ = f.write_text(json.dumps({"class_name": "SelectionPolygonVolume", "orthogonal_axis": "Y",
        ...     "axis_min": -1, "axis_max": 2, "bounding_polygon": [[0, 5, 0], [1, 5, 0], [1, 5, 3]]}))
        >>> v = read_crop_volume(f); v.axis, v.polygon.tolist()
        (1, [[0.0, 0.0], [1.0, 0.0], [1.0, 3.0]])
    """
    path = Path(path)
    what = ("a crop volume .json (SelectionPolygonVolume with orthogonal_axis, axis_min, axis_max and a "
            "bounding_polygon of at least 3 points)")
    try:
        d = json.loads(_text(path, what))
    except json.JSONDecodeError as e:
        raise InputError(f"not valid JSON ({e.msg} at line {e.lineno}); expected {what}", path) from None
    if not isinstance(d, dict):
        raise InputError(f"not a JSON object; expected {what}", path)
    if d.get("class_name", "SelectionPolygonVolume") != "SelectionPolygonVolume":
        raise InputError(f"class_name is {d.get('class_name')!r}; expected {what}", path)
    axis = str(d.get("orthogonal_axis", "")).upper()
    if axis not in _AXES:
        raise InputError(f"orthogonal_axis is {d.get('orthogonal_axis')!r}; expected X, Y or Z", path)
    try:
        lo, hi = float(d["axis_min"]), float(d["axis_max"])
        poly = np.asarray(d["bounding_polygon"], dtype=np.float64)
    except (KeyError, TypeError, ValueError):
        raise InputError(f"axis_min, axis_max or bounding_polygon missing or not numeric; expected {what}",
                         path) from None
    if poly.ndim != 2 or poly.shape[1] != 3 or len(poly) < 3 or not np.isfinite(poly).all():
        raise InputError(f"bounding_polygon has shape {poly.shape}; expected {what}", path)
    if not (np.isfinite(lo) and np.isfinite(hi) and hi >= lo):
        raise InputError(f"axis range [{lo}, {hi}] is empty; expected axis_min <= axis_max", path)
    a = _AXES[axis]
    keep = [i for i in range(3) if i != a]
    return CropVolume(a, lo, hi, np.ascontiguousarray(poly[:, keep]))


def read_frame_mapping(path: str | os.PathLike) -> np.ndarray:
    """Read ``NAME_mapping_reference.txt`` (Tanks and Temples, for trajectories of every video frame):
    the sampled-frame count, the total frame count, then per sampled frame ``k frame`` (1-based).

    Returns:
        (n_sampled,) int64: 0-based index into the full trajectory of each reference camera.
    """
    path = Path(path)
    what = "a frame mapping (sampled count, total count, then lines 'k frame' with 1-based frames)"
    lines = [ln.split() for ln in _text(path, what).splitlines() if ln.strip()]
    try:
        n, total = int(lines[0][0]), int(lines[1][0])
        frames = np.array([int(r[1]) for r in lines[2 : 2 + n]], dtype=np.int64)
    except (IndexError, ValueError):
        raise InputError(f"malformed; expected {what}", path) from None
    if len(frames) != n or (frames < 1).any() or (frames > total).any():
        raise InputError(f"{len(frames)} frames in 1..{total} for {n} declared; expected {what}", path)
    return frames - 1


@dataclass(frozen=True)
class TanksFiles:
    name: str
    gt: Path  # NAME.ply
    crop: Path  # NAME.json
    alignment: Path  # NAME_trans.txt
    reference_log: Path  # NAME_COLMAP_SfM.log
    mapping: Path | None  # NAME_mapping_reference.txt, when present


def tanks_files(folder: str | os.PathLike, name: str | None = None) -> TanksFiles:
    """The ground-truth files of a Tanks and Temples scene folder (``name`` defaults to the folder's)."""
    folder = Path(folder)
    if not folder.is_dir():
        raise InputError("Tanks and Temples scene folder not found; expected NAME.ply, NAME.json, NAME_trans.txt "
                         "and NAME_COLMAP_SfM.log inside", folder)
    name = name or folder.resolve().name
    f = TanksFiles(name, folder / f"{name}.ply", folder / f"{name}.json", folder / f"{name}_trans.txt",
                   folder / f"{name}_COLMAP_SfM.log", None)
    _exists(f.gt, "the scene's ground-truth point cloud")
    _exists(f.crop, "the scene's crop volume")
    _exists(f.alignment, "the scene's alignment matrix")
    _exists(f.reference_log, "the scene's reference COLMAP trajectory")
    mapping = folder / f"{name}_mapping_reference.txt"
    if mapping.exists():
        f = TanksFiles(f.name, f.gt, f.crop, f.alignment, f.reference_log, mapping)
    return f


def read_meshlab_project(path: str | os.PathLike) -> list[tuple[Path, np.ndarray]]:
    """Read a MeshLab project (ETH3D's ``scan_alignment.mlp``): per ``MLMesh`` its file (relative paths
    resolved against the project's folder) and its ``MLMatrix44`` (row-major, scan → global).

    Example:
        >>> import tempfile
        >>> f = Path(tempfile.mkdtemp()) / "scan_alignment.mlp"
        >>> _ = f.write_text('<MeshLabProject><MeshGroup><MLMesh label="a" filename="a.ply"><MLMatrix44>'
        ...                  '1 0 0 5 0 1 0 0 0 0 1 0 0 0 0 1</MLMatrix44></MLMesh></MeshGroup></MeshLabProject>')
        >>> [(p.name, float(m[0, 3])) for p, m in read_meshlab_project(f)]
        [('a.ply', 5.0)]
    """
    path = Path(path)
    what = "a MeshLab project (.mlp) with MeshGroup/MLMesh entries, each with a filename and an MLMatrix44"
    try:
        root = ET.fromstring(_text(path, what))
    except ET.ParseError as e:
        raise InputError(f"not valid XML ({e}); expected {what}", path) from None
    group = root.find("MeshGroup") if root.tag == "MeshLabProject" else None
    meshes = [] if group is None else group.findall("MLMesh")
    if not meshes:
        raise InputError(f"no MeshLabProject/MeshGroup/MLMesh entries; expected {what}", path)
    out = []
    for i, m in enumerate(meshes):
        fn, mat = m.get("filename"), m.find("MLMatrix44")
        if not fn or mat is None or not mat.text:
            raise InputError(f"mesh {i} lacks a filename or an MLMatrix44; expected {what}", path)
        p = Path(fn)
        out.append((p if p.is_absolute() else path.parent / p, _matrix4(path, mat.text, f"mesh {i}'s 4x4 MLMatrix44")))
    return out


def eth3d_project(path: str | os.PathLike) -> Path:
    """The ETH3D ground-truth project: ``path`` itself if it is a file, else
    ``path/dslr_scan_eval/scan_alignment.mlp`` (a scene folder), checked to exist."""
    path = Path(path)
    if path.is_dir():
        path = path / "dslr_scan_eval" / "scan_alignment.mlp"
    return _exists(path, "ETH3D's scan_alignment.mlp (or a scene folder holding dslr_scan_eval/scan_alignment.mlp)")
