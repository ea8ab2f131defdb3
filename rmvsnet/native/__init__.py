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

__all__ = ["available", "disabled_reason", "gru_blend_", "gru_gates_", "library_path", "variance_cost_nhwc"]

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
            raise RuntimeError(f"{cc} failed: {proc.stderr.strip().splitlines()[-1:] or proc.returncode}")
        os.replace(tmp, target)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def _declare(lib: ctypes.CDLL) -> None:
    p, i64, f64, i32 = ctypes.c_void_p, ctypes.c_int64, ctypes.c_double, ctypes.c_int
    for suffix in ("f32", "f64"):
        getattr(lib, f"rmvsnet_variance_cost_{suffix}").argtypes = [p, i64, i64, i64, i64, i64, p, p, p, p, p, i64,
                                                                    f64, p, i32]
        getattr(lib, f"rmvsnet_gru_gates_{suffix}").argtypes = [p, p, p, i64, i64, i64, i32]
        getattr(lib, f"rmvsnet_gru_blend_{suffix}").argtypes = [p, p, p, p, p, i64, i64, i64, i64, i32]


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
        except (OSError, RuntimeError, subprocess.SubprocessError) as e:
            _state["reason"] = f"native kernels unavailable ({e}); using the torch path"
            warnings.warn(f"rmvsnet: {_state['reason']}", stacklevel=3)
            lib = None
    _state["lib"] = lib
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
    lib = _load()
    if lib is None:
        raise RuntimeError(disabled_reason())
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


def _cl_pixels(t: torch.Tensor, name: str) -> tuple[int, int]:
    """(pixels, channels) of a (1, K, h, w) channels-last-contiguous map."""
    if t.dim() != 4 or t.shape[0] != 1 or not t.is_contiguous(memory_format=torch.channels_last):
        raise ValueError(f"{name} must be a (1, K, h, w) channels-last contiguous tensor, got {tuple(t.shape)} "
                         f"strides {t.stride()}")
    return t.shape[2] * t.shape[3], t.shape[1]


def gru_gates_(g: torch.Tensor, h: torch.Tensor, xh: torch.Tensor) -> None:
    """In place: ``xh[:, X:] = σ(g[:, :K]) · h`` and ``g[:, K:] = σ(g[:, K:])``.

    g (1, 2K, h, w) the gates' pre-activations [r, u]; h (1, K, h, w) the state; xh (1, X + K, h, w) the
    cell's [x, h] buffer; all channels-last contiguous, one dtype.
    """
    lib = _load()
    sfx = _suffix(g)
    npix, K2 = _cl_pixels(g, "g")
    _, K = _cl_pixels(h, "h")
    _, XK = _cl_pixels(xh, "xh")
    if K2 != 2 * K or XK <= K or not (g.dtype == h.dtype == xh.dtype) or h.shape[2:] != g.shape[2:] \
            or xh.shape[2:] != g.shape[2:]:
        raise ValueError("gru_gates_: g must have 2K channels, h K and xh more than K, all of one size and dtype")
    getattr(lib, f"rmvsnet_gru_gates_{sfx}")(g.data_ptr(), h.data_ptr(), xh.data_ptr(), npix, K, XK - K,
                                             torch.get_num_threads())


def gru_blend_(c: torch.Tensor, g: torch.Tensor, h: torch.Tensor, xh: torch.Tensor,
               xn: torch.Tensor | None = None) -> None:
    """In place: ``h = u·h + (1 − u)·tanh(c)`` with u = ``g[:, K:]`` (already σ), copied into ``xh[:, X:]``
    and, if given, into ``xn[:, :K]`` (the next cell's [x, h] buffer). Shapes as :func:`gru_gates_`;
    c (1, K, h, w)."""
    lib = _load()
    sfx = _suffix(c)
    npix, K = _cl_pixels(c, "c")
    _, K2 = _cl_pixels(g, "g")
    _, Kh = _cl_pixels(h, "h")
    _, XK = _cl_pixels(xh, "xh")
    XN = 0
    if xn is not None:
        _, XN = _cl_pixels(xn, "xn")
        if XN <= K or xn.dtype != c.dtype or xn.shape[2:] != c.shape[2:]:
            raise ValueError("gru_blend_: xn must have more than K channels, the same size and dtype")
    if K2 != 2 * K or Kh != K or XK <= K or not (c.dtype == g.dtype == h.dtype == xh.dtype) \
            or not (g.shape[2:] == h.shape[2:] == xh.shape[2:] == c.shape[2:]):
        raise ValueError("gru_blend_: c and h must have K channels, g 2K and xh more than K, one size and dtype")
    getattr(lib, f"rmvsnet_gru_blend_{sfx}")(c.data_ptr(), g.data_ptr(), h.data_ptr(), xh.data_ptr(),
                                             None if xn is None else xn.data_ptr(), npix, K, XK - K, XN,
                                             torch.get_num_threads())
