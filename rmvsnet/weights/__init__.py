"""Shipped weights and checkpoint loading.

A weights file is a ``torch.save`` dict ``{"format": "rmvsnet-weights-v1", "regularizer": str,
"state_dict": ..., "meta": {...}}``. Lightning checkpoints (``*.ckpt`` from ``rmvsnet fit``) load too.

Shipped: the project's own GRU and ablation weights, and ``rmvsnet_authors_dtu.pt``, the R-MVSNet authors'
DTU-trained weights of their released architecture (:class:`rmvsnet.models.authors.AuthorsRMVSNet`),
converted by ``scripts/convert_authors_weights.py``; MIT licence and attribution in ``LICENSE.authors_dtu``.
"""

from __future__ import annotations

import os
from pathlib import Path

import torch

from rmvsnet.errors import InputError

__all__ = ["NAMED_WEIGHTS", "SHIPPED", "load_pretrained", "load_state", "load_weights_option", "save_weights",
           "shipped_path"]

FORMAT = "rmvsnet-weights-v1"
SHIPPED = {"gru": "rmvsnet_gru.pt", "spatial": "rmvsnet_spatial.pt", "wta": "rmvsnet_wta.pt",
           "cnn3d": "rmvsnet_cnn3d.pt", "authors-dtu": "rmvsnet_authors_dtu.pt"}
#: names ``--weights`` takes instead of a path: shipped weights of a model that ``--regularizer`` does not name
NAMED_WEIGHTS = ("authors-dtu",)
# keys of the authors' PyTorch port (a plain state dict), to point at the converter
_AUTHORS_PORT_KEYS = ("feature_extractor.conv0_1.0.weight", "gru1.gate_conv.weight")


def shipped_path(regularizer: str = "gru") -> Path:
    return Path(__file__).with_name(SHIPPED.get(regularizer, f"rmvsnet_{regularizer}.pt"))


def save_weights(path: str | os.PathLike, model: torch.nn.Module, regularizer: str, meta: dict | None = None) -> None:
    """Save a model's weights atomically in the shipped format (float32, small)."""
    from rmvsnet.data.io import atomic_path

    state = {k: v.detach().float().cpu() if v.is_floating_point() else v.cpu() for k, v in model.state_dict().items()}
    with atomic_path(path) as tmp:
        torch.save({"format": FORMAT, "regularizer": regularizer, "state_dict": state, "meta": meta or {}}, tmp)


def load_state(path: str | os.PathLike, regularizer: str) -> dict:
    """State dict for ``regularizer`` from a weights file or a Lightning checkpoint, with clear errors."""
    path = Path(path)
    if not path.exists():
        raise InputError("weights file not found", path)
    try:
        obj = torch.load(path, map_location="cpu", weights_only=False)
    except Exception as e:
        raise InputError(f"cannot read weights ({e.__class__.__name__}); expected an rmvsnet .pt or Lightning .ckpt",
                         path) from None
    if isinstance(obj, dict) and obj.get("format") == FORMAT:
        if obj.get("regularizer") != regularizer:
            raise InputError(f"weights are for the '{obj.get('regularizer')}' regularizer, not '{regularizer}'", path)
        return obj["state_dict"]
    if isinstance(obj, dict) and "state_dict" in obj:  # Lightning checkpoint
        hp = obj.get("hyper_parameters", {})
        if hp.get("regularizer", regularizer) != regularizer:
            raise InputError(f"checkpoint is for the '{hp.get('regularizer')}' regularizer, not '{regularizer}'", path)
        sd = {k[len("model."):]: v for k, v in obj["state_dict"].items() if k.startswith("model.")}
        if sd:
            return sd
    if isinstance(obj, dict) and all(k in obj for k in _AUTHORS_PORT_KEYS):
        raise InputError("this is the authors' PyTorch state dict, not an rmvsnet weights file; convert it with "
                         "scripts/convert_authors_weights.py, or use the shipped copy: --weights authors-dtu", path)
    raise InputError("not an rmvsnet weights file or Lightning checkpoint of an rmvsnet model", path)


def load_pretrained(regularizer: str = "gru", path: str | os.PathLike | None = None) -> torch.nn.Module:
    """The model with the shipped weights (or those at ``path``), in eval mode.

    Raises:
        InputError: no weights are shipped for ``regularizer``, the file belongs to another model, or a
            ``path`` is given for the ``zncc`` sweep, which has none.
    """
    from rmvsnet.models import build_model

    model = build_model(regularizer)
    if regularizer == "zncc":  # a classical sweep: weights given for it would be silently ignored
        if path is not None:
            raise InputError("--weights was given but the 'zncc' regularizer has no weights; leave out --weights, "
                             "or pick the --regularizer these weights are for", path)
        return model.eval()
    p = Path(path) if path is not None else shipped_path(regularizer)
    if path is None and not p.exists():
        raise InputError(f"no shipped weights for the '{regularizer}' regularizer; train them with rmvsnet fit "
                         "and pass --weights", p)
    state = load_state(p, regularizer)
    try:
        model.load_state_dict(state)
    except RuntimeError as e:
        first = str(e).splitlines()[0][:200]
        raise InputError(f"weights do not fit the '{regularizer}' model ({first})", p) from None
    return model.eval()


def _declared_model(path: Path) -> str | None:
    """The model an rmvsnet weights file says it holds (None for anything else)."""
    try:
        obj = torch.load(path, map_location="cpu", weights_only=False)
    except Exception:
        return None  # load_state reports it
    return obj.get("regularizer") if isinstance(obj, dict) and obj.get("format") == FORMAT else None


def load_weights_option(regularizer: str = "gru", weights: str | None = None) -> torch.nn.Module:
    """The model that ``--regularizer`` and ``--weights`` select, in eval mode.

    ``weights`` is None (the shipped weights of ``regularizer``), a name of :data:`NAMED_WEIGHTS` (that
    model's shipped weights; ``regularizer`` must be left at "gru") or a path; a weights file of a named
    model (the converted authors' weights) loads as that model whatever ``regularizer`` says.

    Example:
        >>> load_weights_option("gru", "authors-dtu").regularizer_name
        'authors-dtu'
    """
    if weights in NAMED_WEIGHTS:
        if regularizer != "gru":
            raise InputError(f"--weights {weights} is a model of its own; leave out --regularizer {regularizer}")
        return load_pretrained(weights)
    if weights is not None and Path(weights).is_file():
        declared = _declared_model(Path(weights))
        if declared in NAMED_WEIGHTS:
            return load_pretrained(declared, weights)
    return load_pretrained(regularizer, weights)
