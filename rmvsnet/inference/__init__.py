"""The one depth engine: a streaming sweep loop over tiles of the reference view, on a backend (``torch``,
the reference on any device; ``native``, the CPU speed path), with the tiles and the memory model beside
it. Every caller (``rmvsnet depth``/``reconstruct``, ``predict_step``, training validation, the
benchmarks) runs :func:`infer`; the backend is chosen in one place (:func:`choose_backend`).

Imports point down: this package imports ``models``, ``geometry`` and ``native``; nothing below imports it.
"""

from __future__ import annotations

from rmvsnet.inference.backends import Backend, CropSweep, CropViews, NativeBackend, TorchBackend, make_backend
from rmvsnet.inference.engine import DEFAULT_DIRECTION, EngineOptions, crop_views, infer, sweep_features, sweepable
from rmvsnet.inference.features import tiled_features
from rmvsnet.inference.memory import (
    MAX_FEATURE_TILE,
    MEMORY_MODEL,
    MemoryModel,
    choose_tile,
    device_memory_bytes,
    estimate_memory_bytes,
    estimate_model_memory_bytes,
    memory_kw,
    refinement_memory_bytes,
)
from rmvsnet.inference.select import BACKENDS, DEVICES, choose_backend, native_unsupported, resolve_device
from rmvsnet.inference.tiles import (
    DEFAULT_OVERLAP,
    Tile,
    exact_overlap,
    feature_receptive_field,
    regularizer_receptive_radius,
    source_window,
    tile_grid,
)

__all__ = [
    "BACKENDS",
    "DEFAULT_DIRECTION",
    "DEFAULT_OVERLAP",
    "DEVICES",
    "MAX_FEATURE_TILE",
    "MEMORY_MODEL",
    "Backend",
    "CropSweep",
    "CropViews",
    "EngineOptions",
    "MemoryModel",
    "NativeBackend",
    "Tile",
    "TorchBackend",
    "choose_backend",
    "choose_tile",
    "crop_views",
    "device_memory_bytes",
    "estimate_memory_bytes",
    "estimate_model_memory_bytes",
    "exact_overlap",
    "feature_receptive_field",
    "infer",
    "make_backend",
    "memory_kw",
    "native_unsupported",
    "refinement_memory_bytes",
    "regularizer_receptive_radius",
    "resolve_device",
    "source_window",
    "sweep_features",
    "sweepable",
    "tile_grid",
    "tiled_features",
]
