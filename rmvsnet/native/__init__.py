"""Native CPU kernels of the streaming sweep: the fused plane-sweep variance cost and the ConvGRU's
element-wise steps (inference only: no gradients).

``kernels.c`` (shipped with the package) is compiled on first use with the machine's C compiler
(``$CC`` or ``cc``; ``-O3 -march=native -fopenmp``) into a per-user cache (``$RMVSNET_CACHE_DIR``, else
``~/.cache/rmvsnet``), keyed by the source, the compiler, the flags and the CPU, written atomically
(temp file + rename), and loaded with ctypes. Where there is no compiler, or ``RMVSNET_NATIVE=0``,
:func:`available` is False and callers use their pure-torch path (same equations; the tests compare
the two). Tensors must be on the CPU, float32 or float64, channels-last as each function states.

Threads: the kernels run on ``torch.get_num_threads()`` OpenMP threads.
"""

from __future__ import annotations

import ctypes
import hashlib
import os
import platform
import shutil
import subprocess
import sys
import tempfile
import warnings
from pathlib import Path

import torch

__all__ = ["available", "copy_channels_", "disabled_reason", "gru_blend_", "gru_gates_", "library_path",
           "variance_cost_nhwc"]

_SOURCE = Path(__file__).with_name("kernels.c")
_FLAGS = ["-O3", "-march=native", "-fno-math-errno", "-ffp-contract=fast", "-fopenmp", "-shared", "-fPIC",
          "-std=gnu11"]
_state: dict[str, object] = {}


def _cpu_key() -> str:
    """The CPU model and flags (a -march=native binary must not be reused on another CPU)."""
    try:
        text = Path("/proc/cpuinfo").read_text()
        lines = [ln for ln in text.splitlines() if ln.startswith(("model name", "flags"))][:2]
        return "\n".join(lines)
    except OSError:
        return platform.processor() or platform.machine()


def library_path() -> Path:
    """Where the compiled library for this source, compiler and CPU lives (it may not exist yet)."""
    cc = os.environ.get("CC", "cc")
    key = hashlib.sha256(b"\0".join([_SOURCE.read_bytes(), cc.encode(), " ".join(_FLAGS).encode(),
                                     _cpu_key().encode(), sys.platform.encode()])).hexdigest()[:16]
    base = Path(os.environ.get("RMVSNET_CACHE_DIR") or Path.home() / ".cache" / "rmvsnet")
    return base / "native" / f"kernels-{key}.so"


def _build(target: Path) -> None:
    cc = os.environ.get("CC", "cc")
    if shutil.which(cc) is None:
        raise RuntimeError(f"no C compiler ({cc!r} not found)")
    target.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(suffix=".so", dir=target.parent)
    os.close(fd)
    try:
        proc = subprocess.run([cc, *_FLAGS, str(_SOURCE), "-o", tmp, "-lm"], capture_output=True, text=True)
        if proc.returncode != 0:
            last = (proc.stderr.strip().splitlines() or [f"exit code {proc.returncode}"])[-1]
            raise RuntimeError(f"{cc} failed: {last}")
        os.replace(tmp, target)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def _declare(lib: ctypes.CDLL) -> None:
    p, i64, f64, i32 = ctypes.c_void_p, ctypes.c_int64, ctypes.c_double, ctypes.c_int
    for suffix in ("f32", "f64"):
        getattr(lib, f"rmvsnet_variance_cost_{suffix}").argtypes = [p, i64, i64, i64, i64, i64, p, p, p, p, p, i64,
                                                                    f64, p, i32]
        getattr(lib, f"rmvsnet_gru_gates_{suffix}").argtypes = [p, i64, p, i64, p, p, i64, p, i64, i64, i64, i32]
        getattr(lib, f"rmvsnet_gru_blend_{suffix}").argtypes = [p, i64, p, i64, p, i64, p, p, i64, p, i64, p, i64, p,
                                                                i64, i64, i64, i64, i32]
        getattr(lib, f"rmvsnet_copy_channels_{suffix}").argtypes = [p, i64, p, i64, i64, i64, i32]


def _load() -> ctypes.CDLL | None:
    if "lib" in _state:
        return _state["lib"]  # type: ignore[return-value]
    lib = None
    if os.environ.get("RMVSNET_NATIVE", "1").strip().lower() in ("0", "false", "no", "off"):
        _state["reason"] = "disabled by RMVSNET_NATIVE"
    else:
        try:
            path = library_path()
            if not path.exists():
                _build(path)
            lib = ctypes.CDLL(str(path))
            _declare(lib)
        except (OSError, RuntimeError, AttributeError, subprocess.SubprocessError) as e:
            _state["reason"] = f"native kernels unavailable ({e}); using the torch path"
            warnings.warn(f"rmvsnet: {_state['reason']}", stacklevel=3)
            lib = None
    _state["lib"] = lib
    return lib


def _lib() -> ctypes.CDLL:
    lib = _load()
    if lib is None:
        raise RuntimeError(f"rmvsnet native kernels: {_state.get('reason')}")
    return lib


def available() -> bool:
    """Whether the native kernels can be used (builds them on the first call)."""
    return _load() is not None


def disabled_reason() -> str | None:
    """Why :func:`available` is False (None when it is True)."""
    return None if available() else str(_state.get("reason"))


def _suffix(t: torch.Tensor) -> str:
    if t.device.type != "cpu" or t.dtype not in (torch.float32, torch.float64):
        raise ValueError(f"native kernels take CPU float32/float64 tensors, got {t.dtype} on {t.device}")
    return "f32" if t.dtype == torch.float32 else "f64"


def _nhwc_rows(t: torch.Tensor, name: str) -> int:
    """Row stride of a (C, h, w) view whose channels are contiguous and pixels C apart."""
    C = t.shape[0]
    if t.dim() != 3 or t.stride(0) != 1 or t.stride(2) != C or t.stride(1) < t.shape[2] * C:
        raise ValueError(f"{name} must be a (C, h, w) channels-last view (strides (1, >= w*C, C)), "
                         f"got shape {tuple(t.shape)} strides {t.stride()}")
    return t.stride(1)


def variance_cost_nhwc(
    ref: torch.Tensor, sources: list[torch.Tensor], homographies: torch.Tensor, out: torch.Tensor,
    eps: float = 1e-6,
) -> torch.Tensor:
    """Fused plane-sweep warp + variance of 1 + S views on P planes.

    Args:
        ref: (C, h, w) reference features, channels-last view (strides (1, row, C)).
        sources: S tensors (C, hs, ws), channels-last views (each its own window size).
        homographies: (S, P, 3, 3) reference pixel → source window pixel (cast to float64).
        out: (P, h, w, C) contiguous, same dtype: receives E[f²] − E[f]² over the views.
        eps: homogeneous scale at or below which a sample is behind the source (counts as 0).

    Returns:
        ``out``. Samples behind a source or outside it are 0 (as ``rmvsnet.models.cost.variance_cost``).
    """
    lib = _lib()
    sfx = _suffix(ref)
    C, h, w = ref.shape
    S, P = len(sources), homographies.shape[1]
    if tuple(homographies.shape) != (S, P, 3, 3):
        raise ValueError(f"homographies must have shape (S={S}, P, 3, 3), got {tuple(homographies.shape)}")
    if tuple(out.shape) != (P, h, w, C) or not out.is_contiguous() or out.dtype != ref.dtype:
        raise ValueError(f"out must be a contiguous (P={P}, {h}, {w}, {C}) {ref.dtype} tensor")
    ref_rs = _nhwc_rows(ref, "ref")
    rows = [_nhwc_rows(s, f"source {i}") for i, s in enumerate(sources)]
    for i, s in enumerate(sources):
        if s.shape[0] != C or s.dtype != ref.dtype or s.device != ref.device:
            raise ValueError(f"source {i} must have {C} channels and dtype {ref.dtype}")
    Hd = homographies.to(torch.float64).contiguous()
    ptrs = (ctypes.c_void_p * max(S, 1))(*[s.data_ptr() for s in sources])
    hs = torch.tensor([s.shape[1] for s in sources] or [0], dtype=torch.int64)
    ws = torch.tensor([s.shape[2] for s in sources] or [0], dtype=torch.int64)
    rs = torch.tensor(rows or [0], dtype=torch.int64)
    getattr(lib, f"rmvsnet_variance_cost_{sfx}")(
        ref.data_ptr(), ref_rs, h, w, C, S, ptrs, hs.data_ptr(), ws.data_ptr(), rs.data_ptr(), Hd.data_ptr(), P,
        float(eps), out.data_ptr(), torch.get_num_threads())
    return out


def _pixel_map(t: torch.Tensor | None, name: str, channels: int, ref: torch.Tensor) -> tuple[int | None, int]:
    """(data pointer, pixel stride) of a (1, ``channels``, h, w) map whose pixels are evenly spaced and whose
    channels are contiguous (a channels-last tensor or a channel slice of one); (None, 0) for None."""
    if t is None:
        return None, 0
    ok = (t.dim() == 4 and t.shape[0] == 1 and t.shape[1] == channels and t.shape[2:] == ref.shape[2:]
          and t.dtype == ref.dtype and t.device.type == "cpu"
          and (t.stride(1) == 1 or channels == 1) and t.stride(3) >= channels
          and (t.shape[2] == 1 or t.stride(2) == t.shape[3] * t.stride(3)))
    if not ok:
        raise ValueError(f"{name} must be a (1, {channels}, {ref.shape[2]}, {ref.shape[3]}) {ref.dtype} channels-last "
                         f"map (or a channel slice of one), got shape {tuple(t.shape)} strides {t.stride()}")
    return t.data_ptr(), t.stride(3)


def _hidden(h: torch.Tensor) -> int:
    if not (h.dim() == 4 and h.shape[0] == 1 and h.is_contiguous(memory_format=torch.channels_last)):
        raise ValueError(f"h must be a (1, K, h, w) channels-last contiguous tensor, got {tuple(h.shape)} "
                         f"strides {h.stride()}")
    return h.shape[1]


def gru_gates_(g: torch.Tensor, h: torch.Tensor, rh: torch.Tensor, u: torch.Tensor,
               g2: torch.Tensor | None = None) -> None:
    """ConvGRU gates, in place: ``rh = σ(g[:, :K] + g2[:, :K]) · h`` and ``u = σ(g[:, K:] + g2[:, K:])``.

    Args:
        g: (1, 2K, h, w) the gates' pre-activations [r, u]; g2: a second part to add (or None).
        h: (1, K, h, w) the state, channels-last contiguous.
        rh, u: (1, K, h, w) outputs (u may be a slice of g or g2).
        All maps channels-last or channel slices of channels-last tensors (:func:`_pixel_map`), one dtype.
    """
    lib = _lib()
    sfx = _suffix(h)
    K = _hidden(h)
    args = [*_pixel_map(g, "g", 2 * K, h), *_pixel_map(g2, "g2", 2 * K, h), h.data_ptr(),
            *_pixel_map(rh, "rh", K, h), *_pixel_map(u, "u", K, h)]
    if getattr(lib, f"rmvsnet_gru_gates_{sfx}")(*args, h.shape[2] * h.shape[3], K, torch.get_num_threads()):
        raise ValueError(f"hidden width {K} exceeds the kernels' 64")


def gru_blend_(c: torch.Tensor, u: torch.Tensor, h: torch.Tensor, outs: tuple[torch.Tensor, ...] = (),
               c2: torch.Tensor | None = None, copy: tuple[torch.Tensor, torch.Tensor] | None = None) -> None:
    """ConvGRU blend, in place: ``h = u·h + (1 − u)·tanh(c + c2)``, copied into each of ``outs`` (at most 2).

    Args:
        c: (1, K, h, w) the candidate's pre-activation; c2: a second part to add (or None).
        u: (1, K, h, w) the update gate (σ applied, :func:`gru_gates_`).
        h: (1, K, h, w) the state, channels-last contiguous. outs: (1, K, h, w) maps to copy the new state to.
        copy: (dst, src), (1, X, h, w) maps: ``dst.copy_(src)`` in the same pass (:func:`copy_channels_`).
    """
    lib = _lib()
    sfx = _suffix(h)
    K = _hidden(h)
    if len(outs) > 2:
        raise ValueError("gru_blend_ copies the state into at most 2 maps")
    o = [_pixel_map(t, f"outs[{i}]", K, h) for i, t in enumerate(outs)] + [(None, 0)] * (2 - len(outs))
    cp = [(None, 0), (None, 0)]
    XC = 0
    if copy is not None:
        XC = copy[1].shape[1]
        cp = [_pixel_map(copy[1], "copy src", XC, h), _pixel_map(copy[0], "copy dst", XC, h)]
    args = [*_pixel_map(c, "c", K, h), *_pixel_map(c2, "c2", K, h), *_pixel_map(u, "u", K, h), h.data_ptr(),
            *o[0], *o[1], *cp[0], *cp[1], XC]
    if getattr(lib, f"rmvsnet_gru_blend_{sfx}")(*args, h.shape[2] * h.shape[3], K, torch.get_num_threads()):
        raise ValueError(f"hidden width {K} exceeds the kernels' 64")


def copy_channels_(dst: torch.Tensor, src: torch.Tensor) -> None:
    """``dst.copy_(src)`` for (1, K, h, w) channels-last maps or channel slices of them (:func:`_pixel_map`)."""
    lib = _lib()
    sfx = _suffix(src)
    K = src.shape[1]
    ps, ss = _pixel_map(src, "src", K, src)
    pd, sd = _pixel_map(dst, "dst", K, src)
    getattr(lib, f"rmvsnet_copy_channels_{sfx}")(ps, ss, pd, sd, src.shape[2] * src.shape[3], K,
                                                 torch.get_num_threads())
