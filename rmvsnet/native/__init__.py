"""Native CPU kernels of the streaming sweep (inference only: no gradients): the fused plane-sweep variance
cost, the ConvGRU's element-wise steps, planar ConvGRU cells for narrow hidden widths, and Winograd F(4×4, 3×3)
convolutions of channels-last maps, whose output transforms can apply a ConvGRU cell's gates or blend.

``kernels.c`` (shipped with the package) is compiled on first use with the machine's C compiler
(``$CC`` or ``cc``, ``-O3 -fopenmp``, 4–8 CPU s, once) into a per-user cache (``$RMVSNET_CACHE_DIR``, else
``~/.cache/rmvsnet``), keyed by the source, the compiler, the flags and the CPU, written atomically
(temp file + rename), and loaded with ctypes. The instruction set is chosen by the package, not by
``-march=native`` (:func:`isa`): AVX-512 (``-march=x86-64-v4``, 16-float vectors), AVX2 + FMA
(``-march=x86-64-v3``, 8-float vectors and register blocking for 16 registers) or a portable build
(4-float vectors, the compiler's baseline); ``RMVSNET_NATIVE_ISA=avx512|avx2|generic`` forces one. A
compiler that rejects the flags falls back to the next, down to the portable build. Where there is no
compiler, or ``RMVSNET_NATIVE=0``, :func:`available` is False and callers use their pure-torch path (same
equations; the tests compare the two). Tensors must be on the CPU, float32 or float64, channels-last as
each function states.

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

__all__ = [
    "available", "build_flags", "cache_dir", "copy_channels_", "cpu_key", "disabled_reason", "gru_blend_",
    "gru_gates_", "isa", "library_path", "planar_cell_", "planar_maps", "planar_maps_shape", "planar_score",
    "planar_weights", "to_planar_", "variance_cost_nhwc", "winograd_conv3_", "winograd_gru_blend_",
    "winograd_gru_gates_", "winograd_weights",
]

_SOURCE = Path(__file__).with_name("kernels.c")
_COMMON = ["-O3", "-fno-math-errno", "-ffp-contract=fast", "-fopenmp", "-shared", "-fPIC", "-std=gnu11", "-Wno-psabi"]
#: per instruction set, the flag sets to try in turn (the -march levels need GCC >= 11 or Clang >= 12; the
#: -m lists are the same instructions for older compilers); ``-DVL`` is the kernels' vector length in floats
_ISA_FLAGS = {
    "avx512": [["-march=x86-64-v4", "-mprefer-vector-width=512", "-DVL=16"],
               ["-mavx512f", "-mavx512bw", "-mavx512vl", "-mavx512dq", "-mavx2", "-mfma", "-mprefer-vector-width=512",
                "-DVL=16"]],
    "avx2": [["-march=x86-64-v3", "-DVL=8"], ["-mavx2", "-mfma", "-mf16c", "-mbmi", "-mbmi2", "-DVL=8"]],
    "generic": [["-DVL=4"]],
}
#: /proc/cpuinfo flags each level needs (x86-64-v4 and x86-64-v3; "abm" is how Linux names lzcnt)
_ISA_CPU_FLAGS = {
    "avx512": {"avx512f", "avx512bw", "avx512cd", "avx512dq", "avx512vl", "avx2", "fma"},
    "avx2": {"avx", "avx2", "fma", "bmi1", "bmi2", "f16c", "movbe", "abm", "xsave"},
}
_state: dict[str, object] = {}


def cpu_key() -> str:
    """The CPU model and flags (a binary built for one instruction set must not be reused on another CPU; a
    measured choice of backend belongs to one CPU)."""
    try:
        text = Path("/proc/cpuinfo").read_text()
        lines = [ln for ln in text.splitlines() if ln.startswith(("model name", "flags"))][:2]
        return "\n".join(lines)
    except OSError:
        return platform.processor() or platform.machine()


def isa() -> str:
    """The instruction set the kernels are built for: ``RMVSNET_NATIVE_ISA`` if set, else the best of
    ``"avx512"`` (x86-64-v4), ``"avx2"`` (x86-64-v3) and ``"generic"`` that this CPU runs.

    Example:
        >>> isa() in ("avx512", "avx2", "generic")
        True
    """
    forced = os.environ.get("RMVSNET_NATIVE_ISA", "").strip().lower()
    if forced:
        if forced not in _ISA_FLAGS:
            raise ValueError(f"RMVSNET_NATIVE_ISA must be one of {', '.join(_ISA_FLAGS)}, got {forced!r}")
        return forced
    if platform.machine().lower() not in ("x86_64", "amd64"):
        return "generic"
    flags = set()
    for line in cpu_key().splitlines():
        if line.startswith("flags"):
            flags = set(line.split(":", 1)[-1].split())
    for name in ("avx512", "avx2"):
        if _ISA_CPU_FLAGS[name] <= flags:
            return name
    return "generic"


def _candidates() -> list[list[str]]:
    """Flag sets to build with, best first: this ISA's, then the lower levels' (the portable build last)."""
    order = list(_ISA_FLAGS)
    return [[*_COMMON, *f] for name in order[order.index(isa()):] for f in _ISA_FLAGS[name]]


def _path_for(flags: list[str]) -> Path:
    cc = os.environ.get("CC", "cc")
    key = hashlib.sha256(b"\0".join([_SOURCE.read_bytes(), cc.encode(), " ".join(flags).encode(),
                                     cpu_key().encode(), sys.platform.encode()])).hexdigest()[:16]
    return cache_dir() / "native" / f"kernels-{key}.so"


def library_path() -> Path:
    """Where the compiled library for this source, compiler, flags and CPU lives (it may not exist yet): the
    one loaded, once :func:`available` has run, else the first choice's."""
    return _state.get("path") or _path_for(_candidates()[0])  # type: ignore[return-value]


def build_flags() -> list[str]:
    """The compiler flags of the library loaded (the first choice's before :func:`available` has run)."""
    return list(_state.get("flags") or _candidates()[0])  # type: ignore[arg-type]


def cache_dir() -> Path:
    """The per-user cache of compiled kernels and measured choices: ``$RMVSNET_CACHE_DIR``, else
    ``~/.cache/rmvsnet`` (it may not exist yet)."""
    return Path(os.environ.get("RMVSNET_CACHE_DIR") or Path.home() / ".cache" / "rmvsnet")


def _build(target: Path, flags: list[str]) -> None:
    cc = os.environ.get("CC", "cc")
    if shutil.which(cc) is None:
        raise RuntimeError(f"no C compiler ({cc!r} not found)")
    target.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(suffix=".so", dir=target.parent)
    os.close(fd)
    try:
        proc = subprocess.run([cc, *flags, str(_SOURCE), "-o", tmp, "-lm"], capture_output=True, text=True)
        if proc.returncode != 0:
            last = (proc.stderr.strip().splitlines() or [f"exit code {proc.returncode}"])[-1]
            raise RuntimeError(f"{cc} failed: {last}")
        os.replace(tmp, target)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def _build_first(candidates: list[list[str]]) -> tuple[Path, list[str]]:
    """The library of the first flag set that is cached or builds (the last error if none does)."""
    error: Exception = RuntimeError("no flags to build with")
    for flags in candidates:
        path = _path_for(flags)
        if path.exists():
            return path, flags
        try:
            _build(path, flags)
            return path, flags
        except RuntimeError as e:
            error = e
            if "not found" in str(e):  # no compiler: no other flags will help
                break
    raise error


def _declare(lib: ctypes.CDLL) -> None:
    p, i64, f64, i32 = ctypes.c_void_p, ctypes.c_int64, ctypes.c_double, ctypes.c_int
    for suffix in ("f32", "f64"):
        getattr(lib, f"rmvsnet_variance_cost_{suffix}").argtypes = [p, i64, i64, i64, i64, i64, p, p, p, p, p, i64,
                                                                    f64, p, i32]
        getattr(lib, f"rmvsnet_gru_gates_{suffix}").argtypes = [p, i64, p, i64, p, p, i64, p, i64, i64, i64, i32]
        getattr(lib, f"rmvsnet_gru_blend_{suffix}").argtypes = [p, i64, p, i64, p, i64, p, p, i64, p, i64, p, i64, p,
                                                                i64, i64, i64, i64, i32]
        getattr(lib, f"rmvsnet_copy_channels_{suffix}").argtypes = [p, i64, p, i64, i64, i64, i32]
        getattr(lib, f"rmvsnet_planar_cell_{suffix}").argtypes = [p, i64, p, p, p, i64, p, p, p, p, i64, i64, i64, i64,
                                                                  i32]
        getattr(lib, f"rmvsnet_planar_score_{suffix}").argtypes = [p, i64, p, p, p, i64, i64, i64, i64, i64, i32]
        getattr(lib, f"rmvsnet_to_planar_{suffix}").argtypes = [p, i64, i64, i64, i64, i64, p, i64, i64, i32]
        getattr(lib, f"rmvsnet_winograd_conv3_{suffix}").argtypes = [p, i64, i64, i64, p, i64, i64, i64, i64, i64,
                                                                     p, p, p, i64, i64, i64,
                                                                     ctypes.POINTER(_Epilogue), i32]
        # return types, set once with the argument types: the kernels that check a width return nonzero on
        # failure (c_int, checked by their wrappers); the others return nothing
        for name in ("gru_gates", "gru_blend", "planar_cell"):
            getattr(lib, f"rmvsnet_{name}_{suffix}").restype = i32
        for name in ("variance_cost", "copy_channels", "planar_score", "to_planar", "winograd_conv3"):
            getattr(lib, f"rmvsnet_{name}_{suffix}").restype = None


def _load() -> ctypes.CDLL | None:
    if "lib" in _state:
        return _state["lib"]  # type: ignore[return-value]
    lib = None
    if os.environ.get("RMVSNET_NATIVE", "1").strip().lower() in ("0", "false", "no", "off"):
        _state["reason"] = "disabled by RMVSNET_NATIVE"
    else:
        try:
            path, flags = _build_first(_candidates())
            lib = ctypes.CDLL(str(path))
            _declare(lib)
            _state["path"], _state["flags"] = path, flags
        except (OSError, RuntimeError, AttributeError, ValueError, subprocess.SubprocessError) as e:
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


def _cpu(name: str, *tensors: torch.Tensor | None) -> None:
    """Every tensor given lies in CPU memory (a pointer to another device's memory would crash the kernels)."""
    for t in tensors:
        if t is not None and t.device.type != "cpu":
            raise ValueError(f"{name} must be on the CPU, got a tensor on {t.device}")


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
    _cpu("variance_cost_nhwc's tensors", homographies, out, *sources)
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
    ok = t.dim() == 4 and t.shape[0] == 1 and t.shape[1] == channels and t.shape[2:] == ref.shape[2:]
    if ok:  # torch's strides of a size-1 dimension are arbitrary: the pixel stride is the next one up
        H, W = t.shape[2:]
        ps = t.stride(3) if W > 1 else t.stride(2) if H > 1 else channels
        ok = (t.dtype == ref.dtype and t.device.type == "cpu" and (t.stride(1) == 1 or channels == 1)
              and ps >= channels and (H == 1 or t.stride(2) == W * ps))
    if not ok:
        raise ValueError(f"{name} must be a (1, {channels}, {ref.shape[2]}, {ref.shape[3]}) {ref.dtype} channels-last "
                         f"map (or a channel slice of one), got shape {tuple(t.shape)} strides {t.stride()}")
    return t.data_ptr(), ps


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


# ------------------------------------------------------------------------------------------------ planar maps
#: zero columns before x = 0 in a planar map's rows (64 bytes of float32: the rows stay aligned for every VL)
_PLANAR_LEFT = 16
#: widest hidden state of :func:`planar_cell_`
PLANAR_MAX_HIDDEN = 4


def _planar_row_stride(w: int) -> int:
    return -(-w // 64) * 64 + 2 * _PLANAR_LEFT


def planar_maps_shape(n: int, height: int, width: int) -> tuple[int, int, int]:
    """The shape of the tensor that :func:`planar_maps` allocates."""
    return n, height + 2, _planar_row_stride(width)


def planar_maps(n: int, height: int, width: int, dtype: torch.dtype) -> torch.Tensor:
    """n zeroed planar maps in the padded layout the planar kernels read: an (n, height, width) view of an
    (n, height + 2, ceil64(width) + 32) tensor (a zero row above and below, zero columns on both sides)."""
    base = torch.zeros(planar_maps_shape(n, height, width), dtype=dtype)
    return base[:, 1 : height + 1, _PLANAR_LEFT : _PLANAR_LEFT + width]


def _planar(t: torch.Tensor, name: str, channels: int | None, like: torch.Tensor) -> int:
    """Data pointer of a (channels, h, w) slice of :func:`planar_maps` (checked: its geometry and storage)."""
    h, w = like.shape[-2:]
    rs = _planar_row_stride(w)
    ps = (h + 2) * rs
    first = t.storage_offset() - rs - _PLANAR_LEFT
    ok = (t.dim() == 3 and (channels is None or t.shape[0] == channels) and tuple(t.shape[1:]) == (h, w)
          and t.stride() == (ps, rs, 1) and t.dtype == like.dtype and t.device.type == "cpu"
          and first >= 0 and first % ps == 0
          and t.untyped_storage().nbytes() >= (first + t.shape[0] * ps) * t.element_size())
    if not ok:
        raise ValueError(f"{name} must be a ({channels or 'C'}, {h}, {w}) {like.dtype} slice of planar_maps(), got "
                         f"shape {tuple(t.shape)} strides {t.stride()}")
    return t.data_ptr()


def to_planar_(dst: torch.Tensor, src: torch.Tensor) -> None:
    """``dst.copy_(src[0])``: a (1, C, h, w) channels-last map (or channel slice) into (C, h, w) planar maps."""
    lib = _lib()
    sfx = _suffix(src)
    C, h, w = src.shape[1:]
    ptr, spx = _pixel_map(src, "src", C, src)
    getattr(lib, f"rmvsnet_to_planar_{sfx}")(ptr, w * spx, spx, C, h, w, _planar(dst, "dst", C, src[0]),
                                             (h + 2) * _planar_row_stride(w), _planar_row_stride(w),
                                             torch.get_num_threads())


def _taps_last(weight: torch.Tensor) -> torch.Tensor:
    """(CO, CI, 3, 3) → (CI, 3, 3, CO) contiguous, the planar kernels' weight layout."""
    if weight.dim() != 4 or tuple(weight.shape[2:]) != (3, 3):
        raise ValueError(f"planar kernels take 3x3 convolutions, got weight shape {tuple(weight.shape)}")
    return weight.permute(1, 2, 3, 0).contiguous()


def planar_cell_(x: torch.Tensor, h: torch.Tensor, rh: torch.Tensor, u: torch.Tensor,
                 gates: tuple[torch.Tensor, torch.Tensor], candidate: tuple[torch.Tensor, torch.Tensor]) -> None:
    """One ConvGRU cell on planar maps, in place: ``r, u = σ(conv([x, h]))``, ``rh = r·h``,
    ``h = u·h + (1 − u)·tanh(conv([x, rh]))`` (3×3 convolutions, zero padding 1).

    Args:
        x: (X, h, w) input, h: (K, h, w) state (updated), rh, u: (K, h, w) scratch; all :func:`planar_maps`
            slices of one dtype. K ≤ :data:`PLANAR_MAX_HIDDEN`.
        gates: (weight (2K, X + K, 3, 3), bias (2K,)); candidate: (weight (K, X + K, 3, 3), bias (K,)), in
            :func:`planar_weights` layout.
    """
    lib = _lib()
    sfx = _suffix(h)
    K, X = h.shape[0], x.shape[0]
    if K > PLANAR_MAX_HIDDEN:
        raise ValueError(f"planar cells take hidden widths up to {PLANAR_MAX_HIDDEN}, got {K}")
    (wg, bg), (wc, bc) = gates, candidate
    _cpu("planar_cell_'s weights", wg, bg, wc, bc)
    for name, t, n in (("gates weight", wg, (X + K) * 9 * 2 * K), ("gates bias", bg, 2 * K),
                       ("candidate weight", wc, (X + K) * 9 * K), ("candidate bias", bc, K)):
        if not (t.is_contiguous() and t.numel() == n and t.dtype == h.dtype):
            raise ValueError(f"{name}: expected {n} contiguous {h.dtype} values in planar_weights layout")
    ptrs = [_planar(x, "x", X, h), _planar(h, "h", K, h), _planar(rh, "rh", K, h), _planar(u, "u", K, h)]
    H, W = h.shape[1:]
    rs = _planar_row_stride(W)
    if getattr(lib, f"rmvsnet_planar_cell_{sfx}")(ptrs[0], X, ptrs[1], ptrs[2], ptrs[3], K, wg.data_ptr(),
                                                  bg.data_ptr(), wc.data_ptr(), bc.data_ptr(), H, W, (H + 2) * rs,
                                                  rs, torch.get_num_threads()):
        raise ValueError(f"hidden width {K} exceeds the planar kernels' {PLANAR_MAX_HIDDEN}")


def planar_weights(weight: torch.Tensor, bias: torch.Tensor | None) -> tuple[torch.Tensor, torch.Tensor]:
    """A 3×3 conv's (weight (CO, CI, 3, 3), bias (CO,) or None) in the planar kernels' layout."""
    b = torch.zeros(weight.shape[0], dtype=weight.dtype) if bias is None else bias.detach().contiguous()
    return _taps_last(weight.detach()), b


def planar_score(x: torch.Tensor, conv: tuple[torch.Tensor, torch.Tensor], out: torch.Tensor) -> None:
    """``out = conv(x)`` for a 3×3, one-output conv of planar maps x (K, h, w) into out (h, w) (rows contiguous).

    conv: (weight (1, K, 3, 3), bias (1,)) in :func:`planar_weights` layout.
    """
    lib = _lib()
    sfx = _suffix(x)
    K, H, W = x.shape
    wt, b = conv
    _cpu("planar_score's weights and out", wt, b, out)
    if not (wt.is_contiguous() and wt.numel() == K * 9 and b.numel() == 1 and wt.dtype == b.dtype == x.dtype):
        raise ValueError(f"score conv: expected a ({K}, 3, 3, 1) weight and one bias of {x.dtype}")
    if not (out.dim() == 2 and tuple(out.shape) == (H, W) and out.stride(1) == 1 and out.dtype == x.dtype):
        raise ValueError(f"out must be an ({H}, {W}) {x.dtype} map with contiguous rows, got {tuple(out.shape)} "
                         f"strides {out.stride()}")
    rs = _planar_row_stride(W)
    getattr(lib, f"rmvsnet_planar_score_{sfx}")(_planar(x, "x", K, x), K, wt.data_ptr(), b.data_ptr(),
                                                out.data_ptr(), out.stride(0), H, W, (H + 2) * rs, rs,
                                                torch.get_num_threads())


# ------------------------------------------------------------------------------------------------ Winograd
#: Winograd F(4x4, 3x3)'s filter transform G (the input and output transforms live in kernels.c)
_WINOGRAD_G = torch.tensor([[1 / 4, 0, 0], [-1 / 6, -1 / 6, -1 / 6], [-1 / 6, 1 / 6, -1 / 6],
                            [1 / 24, 1 / 12, 1 / 6], [1 / 24, -1 / 12, 1 / 6], [0, 0, 1]], dtype=torch.float64)
#: channel counts of the Winograd convolutions are multiples of this (the kernels' vector length)
WINOGRAD_CHANNELS = 16


def winograd_weights(weight: torch.Tensor) -> torch.Tensor:
    """A 3×3 conv's weight (Cout, Cin, 3, 3) → Winograd F(4×4, 3×3)'s transformed filters U (36, Cin, Cout),
    U[6a + b] = (G g Gᵀ)[a, b] (computed in float64, returned in the weight's dtype)."""
    if weight.dim() != 4 or tuple(weight.shape[2:]) != (3, 3):
        raise ValueError(f"Winograd F(4x4, 3x3) takes 3x3 convolutions, got weight shape {tuple(weight.shape)}")
    G = _WINOGRAD_G
    u = torch.einsum("ak,oikl,bl->abio", G, weight.detach().to(torch.float64), G)  # (6, 6, Cin, Cout)
    return u.reshape(36, *u.shape[2:]).to(weight.dtype).contiguous()


class _Epilogue(ctypes.Structure):
    """kernels.c's ``wino_epilogue``: what the Winograd output transform does with each output vector."""

    _fields_ = [("mode", ctypes.c_int64), ("K", ctypes.c_int64), ("h", ctypes.c_void_p), ("sh", ctypes.c_int64),
                ("u", ctypes.c_void_p), ("su", ctypes.c_int64), ("o1", ctypes.c_void_p), ("so1", ctypes.c_int64),
                ("o2", ctypes.c_void_p), ("so2", ctypes.c_int64)]


def _winograd(x: torch.Tensor, x2: torch.Tensor | None, U: torch.Tensor, bias: torch.Tensor | None, Cout: int,
              out: tuple[int | None, int], ep: _Epilogue) -> None:
    lib = _lib()
    sfx = _suffix(x)
    C1, h, w = x.shape[1:]
    C2 = 0 if x2 is None else x2.shape[1]
    _cpu("the Winograd conv's U and bias", U, bias)
    if C1 % WINOGRAD_CHANNELS or C2 % WINOGRAD_CHANNELS or Cout % WINOGRAD_CHANNELS:
        raise ValueError(f"Winograd conv takes channel counts that are multiples of {WINOGRAD_CHANNELS}, "
                         f"got {C1}{f' + {C2}' if C2 else ''} -> {Cout}")
    if not (U.is_contiguous() and tuple(U.shape) == (36, C1 + C2, Cout) and U.dtype == x.dtype):
        raise ValueError(f"U must be a contiguous (36, {C1 + C2}, {Cout}) {x.dtype} tensor from winograd_weights, "
                         f"got {tuple(U.shape)}")
    if bias is not None and not (bias.is_contiguous() and bias.numel() == Cout and bias.dtype == x.dtype):
        raise ValueError(f"bias must hold {Cout} contiguous {x.dtype} values")
    px, sx = _pixel_map(x, "x", C1, x)
    px2, sx2 = _pixel_map(x2, "x2", C2, x)
    po, so = out
    getattr(lib, f"rmvsnet_winograd_conv3_{sfx}")(px, sx, w * sx, C1, px2, sx2, w * sx2, C2, h, w, U.data_ptr(),
                                                  None if bias is None else bias.data_ptr(), po, so, w * so, Cout,
                                                  ctypes.byref(ep), torch.get_num_threads())


def winograd_conv3_(x: torch.Tensor, U: torch.Tensor, bias: torch.Tensor | None, out: torch.Tensor,
                    x2: torch.Tensor | None = None, relu: bool = False) -> None:
    """``out = conv2d(cat([x, x2]), weight, bias, padding=1)`` (then ReLU'd if ``relu``) by Winograd F(4×4, 3×3),
    for channels-last maps.

    Args:
        x: (1, C1, h, w), x2: (1, C2, h, w) or None, out: (1, Cout, h, w): channels-last maps or channel slices
            of them (:func:`_pixel_map`), out not overlapping the inputs; channel counts multiples of
            :data:`WINOGRAD_CHANNELS`.
        U: (36, C1 + C2, Cout) from :func:`winograd_weights`. bias: (Cout,) or None.
    """
    _winograd(x, x2, U, bias, out.shape[1], _pixel_map(out, "out", out.shape[1], x),
              _Epilogue(mode=3 if relu else 0))


def winograd_gru_gates_(x: torch.Tensor, U: torch.Tensor, bias: torch.Tensor | None, h: torch.Tensor,
                        rh: torch.Tensor, u: torch.Tensor) -> None:
    """A ConvGRU cell's gates, the conv and the activations in one pass: ``g = conv2d(cat([x, h]), weight, bias,
    padding=1)``, ``rh = σ(g[:, :K]) · h``, ``u = σ(g[:, K:])`` (:func:`gru_gates_`).

    Args:
        x: (1, X, h, w) the cell's input; h: (1, K, h, w) the state, channels-last contiguous.
        U: (36, X + K, 2K), bias (2K,) (:func:`winograd_weights`). rh, u: (1, K, h, w) outputs, overlapping
            neither x nor h. Channel counts multiples of :data:`WINOGRAD_CHANNELS`; maps as :func:`_pixel_map`.
    """
    K = _hidden(h)
    ep = _Epilogue(mode=1, K=K, h=h.data_ptr(), sh=K)
    ep.o1, ep.so1 = _pixel_map(rh, "rh", K, h)
    ep.u, ep.su = _pixel_map(u, "u", K, h)
    _winograd(x, h, U, bias, 2 * K, (None, 0), ep)


def winograd_gru_blend_(x: torch.Tensor, rh: torch.Tensor, U: torch.Tensor, bias: torch.Tensor | None,
                        u: torch.Tensor, h: torch.Tensor, outs: tuple[torch.Tensor, ...] = ()) -> None:
    """A ConvGRU cell's candidate and blend in one pass: ``h = u·h + (1 − u)·tanh(conv2d(cat([x, rh]), weight, bias,
    padding=1))``, copied into each of ``outs`` (at most 2; :func:`gru_blend_`).

    Args:
        x: (1, X, h, w) the cell's input; rh: (1, K, h, w) r ⊙ h (:func:`winograd_gru_gates_`).
        U: (36, X + K, K), bias (K,). u: (1, K, h, w) the update gate; h: (1, K, h, w) the state (updated),
            channels-last contiguous. outs: (1, K, h, w) maps. Nothing written may overlap x or rh.
    """
    K = _hidden(h)
    if len(outs) > 2:
        raise ValueError("winograd_gru_blend_ copies the state into at most 2 maps")
    ep = _Epilogue(mode=2, K=K, h=h.data_ptr(), sh=K)
    ep.u, ep.su = _pixel_map(u, "u", K, h)
    if outs:
        ep.o1, ep.so1 = _pixel_map(outs[0], "outs[0]", K, h)
    if len(outs) == 2:
        ep.o2, ep.so2 = _pixel_map(outs[1], "outs[1]", K, h)
    _winograd(x, rh, U, bias, K, (None, 0), ep)
