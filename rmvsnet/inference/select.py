"""The one place that decides which backend runs and on which device.

:func:`choose_backend`: the torch backend wherever the native one cannot run (not a CPU, a dtype other than
float32/float64, a model whose ``native_ok`` is not True or whose ``tileable`` is False, the kernels
unbuilt or switched off with ``RMVSNET_NATIVE=0``); where both can, ``auto`` times both on a few planes
of a small problem with this model's architecture (random features, the sweep only; interleaved, median
of 3) and keeps the faster, cached as JSON in the kernel cache (``$RMVSNET_CACHE_DIR``, else
``~/.cache/rmvsnet``; ``backend-choice.json``) keyed by the CPU model and flags, the torch version, the
thread count, the dtype and the architecture. The choice is logged once per process (``logging`` INFO,
logger ``rmvsnet.inference``).

:func:`resolve_device`: ``auto`` → CUDA when available, else the CPU; ``cuda`` without CUDA is an
:class:`~rmvsnet.errors.InputError`.
"""

from __future__ import annotations

import hashlib
import json
import logging
import math
import os
import statistics
import tempfile
import time
from pathlib import Path

import torch
from torch import nn

from rmvsnet import native
from rmvsnet.errors import InputError

__all__ = ["BACKENDS", "DEVICES", "backend_cache_path", "choose_backend", "measure_backends", "native_unsupported",
           "resolve_device"]

BACKENDS = ("auto", "torch", "native")
DEVICES = ("auto", "cpu", "cuda")
#: The measurement: feature-map size (h, w), source views, planes timed per repeat, chunk, repeats.
PROBE_SIZE = (64, 96)
PROBE_SOURCES = 2
PROBE_PLANES = 4
PROBE_CHUNK = 4
PROBE_REPEATS = 3

log = logging.getLogger("rmvsnet.inference")
_memo: dict[str, str] = {}


def resolve_device(name: str | torch.device = "auto") -> torch.device:
    """``"auto"`` → ``cuda`` when CUDA is available, else ``cpu``; ``"cpu"``; ``"cuda"`` (or ``"cuda:1"``).

    Raises:
        InputError: an unknown name, or CUDA asked for where there is none.

    Example:
        >>> resolve_device("cpu")
        device(type='cpu')
    """
    if isinstance(name, torch.device):
        name = str(name)
    text = str(name).strip().lower()
    if text == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if text == "cpu":
        return torch.device("cpu")
    if text == "cuda" or text.startswith("cuda:"):
        if not torch.cuda.is_available():
            raise InputError(f"--device {text}: CUDA is not available here (torch {torch.__version__}"
                             f"{', built without CUDA' if torch.version.cuda is None else ''}); use --device cpu")
        return torch.device(text)
    raise InputError(f"--device must be one of {', '.join(DEVICES)}, got {name!r}")


def native_unsupported(model: nn.Module, device: torch.device | str, dtype: torch.dtype) -> str | None:
    """Why the native backend cannot run this model here (None when it can)."""
    device = torch.device(device)
    if device.type != "cpu":
        return f"the native kernels run on the CPU only, not {device.type}"
    if dtype not in (torch.float32, torch.float64):
        return f"the native kernels take float32/float64, not {dtype}"
    if not getattr(model, "tileable", True):
        return f"{type(model).__name__} runs untiled on the torch backend only"
    if getattr(model, "native_ok", False) is not True:
        return f"the native kernels do not implement {type(model).__name__}'s layers"
    if not native.available():
        return str(native.disabled_reason())
    return None


def _architecture(model: nn.Module) -> str:
    """The regularizer's and feature net's parameter shapes (speed depends on them, not on the values)."""
    parts = [type(model.regularizer).__name__]
    parts += [f"{n}:{tuple(p.shape)}" for n, p in model.regularizer.named_parameters()]
    parts.append(f"C={model.feature_net.out_channels}")
    return ";".join(parts)


def _cache_key(model: nn.Module, dtype: torch.dtype) -> str:
    text = "\n".join([native.cpu_key(), torch.__version__, f"threads={torch.get_num_threads()}", str(dtype),
                      _architecture(model), native.library_path().name])
    return hashlib.sha256(text.encode()).hexdigest()[:20]


def backend_cache_path() -> Path:
    """Where measured choices are cached (``backend-choice.json`` in the kernel cache folder)."""
    return native.cache_dir() / "backend-choice.json"


def _read_cache() -> dict:
    try:
        data = json.loads(backend_cache_path().read_text())
        return data if isinstance(data, dict) else {}
    except (OSError, ValueError):
        return {}


def _write_cache(key: str, entry: dict) -> None:
    """Merge one entry into the cache file, atomically (temp file + rename); a read-only cache is skipped."""
    path = backend_cache_path()
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        data = _read_cache()
        data[key] = entry
        fd, tmp = tempfile.mkstemp(suffix=".json", dir=path.parent)
        with os.fdopen(fd, "w") as f:
            json.dump(data, f, indent=1, sort_keys=True)
        os.replace(tmp, path)
    except OSError as e:
        log.debug("backend choice not cached (%s)", e)


def _probe_problem(model: nn.Module, dtype: torch.dtype):
    """Random features of 1 + PROBE_SOURCES views and an inward-looking rig at feature resolution."""
    h, w = PROBE_SIZE
    n = 1 + PROBE_SOURCES
    g = torch.Generator().manual_seed(0)
    feats = torch.randn(n, model.feature_net.out_channels, h, w, generator=g, dtype=dtype)
    f = 1.2 * w
    K = torch.tensor([[f, 0, (w - 1) / 2], [0, f, (h - 1) / 2], [0, 0, 1.0]], dtype=dtype).repeat(n, 1, 1)
    E = torch.eye(4, dtype=dtype).repeat(n, 1, 1)
    for v in range(1, n):
        a = 2 * math.pi * v / (n - 1)
        E[v, 0, 3], E[v, 1, 3] = 0.1 * math.cos(a), 0.1 * math.sin(a)
    depths = torch.linspace(1.0, 3.0, PROBE_PLANES, dtype=dtype)
    return feats, K, E, depths


def measure_backends(model: nn.Module, dtype: torch.dtype = torch.float32) -> dict[str, float]:
    """Seconds per plane of each backend's sweep (cost + regularizer) on a small problem with this model's
    architecture: one warm-up each, then PROBE_REPEATS interleaved runs of PROBE_PLANES planes; medians."""
    from rmvsnet.inference.backends import NativeBackend, TorchBackend
    from rmvsnet.inference.engine import sweep_features

    feats, K, E, depths = _probe_problem(model, dtype)
    layouts = {"torch": feats, "native": feats.permute(0, 2, 3, 1).contiguous().permute(0, 3, 1, 2)}
    backends = {"torch": TorchBackend(), "native": NativeBackend()}
    times: dict[str, list[float]] = {name: [] for name in backends}
    with torch.no_grad():
        for name, b in backends.items():  # warm-up: allocations, oneDNN primitives
            sweep_features(model, layouts[name], K, E, depths, b, chunk=PROBE_CHUNK, max_planes=PROBE_CHUNK)
        for _ in range(PROBE_REPEATS):
            for name, b in backends.items():
                t0 = time.perf_counter()
                sweep_features(model, layouts[name], K, E, depths, b, chunk=PROBE_CHUNK)
                times[name].append((time.perf_counter() - t0) / PROBE_PLANES)
    return {name: statistics.median(ts) for name, ts in times.items()}


def choose_backend(model: nn.Module, device: torch.device | str = "cpu", dtype: torch.dtype = torch.float32,
                   requested: str = "auto") -> str:
    """``"torch"`` or ``"native"`` for this model on this device (module docstring).

    Args:
        model: the model the engine sweeps (its ``regularizer`` and ``feature_net``).
        device, dtype: where and in what the sweep runs (the images').
        requested: ``"auto"``, ``"torch"`` or ``"native"`` (forced; ``native`` where it cannot run is an
            :class:`~rmvsnet.errors.InputError` naming why).
    """
    if requested not in BACKENDS:
        raise InputError(f"--backend must be one of {', '.join(BACKENDS)}, got {requested!r}")
    if requested == "torch":
        return "torch"
    why_not = native_unsupported(model, device, dtype)
    if requested == "native":
        if why_not is not None:
            raise InputError(f"--backend native: {why_not}")
        return "native"
    if why_not is not None:
        return _note("torch", f"auto: {why_not}")
    key = _cache_key(model, dtype)
    if key in _memo:
        return _memo[key]
    entry = _read_cache().get(key)
    if not (isinstance(entry, dict) and entry.get("backend") in ("torch", "native")):
        per_plane = measure_backends(model, dtype)
        entry = {"backend": min(per_plane, key=per_plane.get), "seconds_per_plane": per_plane,
                 "cpu": native.cpu_key().splitlines()[0] if native.cpu_key() else "", "torch": torch.__version__,
                 "threads": torch.get_num_threads(), "dtype": str(dtype), "probe": f"{PROBE_SIZE[1]}x{PROBE_SIZE[0]} "
                 f"feature px, {1 + PROBE_SOURCES} views, {PROBE_PLANES} planes, median of {PROBE_REPEATS}"}
        _write_cache(key, entry)
        how = "measured"
    else:
        how = "cached"
    spp = entry.get("seconds_per_plane", {})
    detail = ", ".join(f"{k} {1e3 * v:.1f} ms" for k, v in sorted(spp.items()) if isinstance(v, int | float))
    _memo[key] = _note(entry["backend"], f"auto, {how} per plane of the probe: {detail}")
    return _memo[key]


_noted: set[tuple[str, str]] = set()


def _note(backend: str, why: str) -> str:
    if (backend, why) not in _noted:
        _noted.add((backend, why))
        log.info("depth backend: %s (%s)", backend, why)
    return backend
