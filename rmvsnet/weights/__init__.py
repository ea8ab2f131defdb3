"""Shipped weights and checkpoint loading.

A weights file is a ``torch.save`` dict ``{"format": "rmvsnet-weights-v1", "regularizer": str,
"state_dict": ..., "meta": {...}}``. Lightning checkpoints (``*.ckpt`` from ``rmvsnet fit``) and plain state
dicts (``torch.save(model.state_dict(), path)``) load too.

Loading never runs code from the file: every file is unpickled with ``torch.load(weights_only=True)``,
which rebuilds tensors and plain containers only, plus the few types of :data:`CHECKPOINT_SAFE_TYPES`
that a Lightning checkpoint may hold. A file that needs anything else is refused with a one-line error;
``rmvsnet export-weights --trust-pickle CKPT OUT.pt`` converts a checkpoint its owner trusts into a
tensors-only weights file. A state dict is checked before it reaches the model: a mapping of the model's
keys to tensors of its shapes, all finite (NaN weights would give a plausible-looking depth = d_min map).

Shipped: the project's own GRU and ablation weights, ``rmvsnet_authors_dtu.pt``, the R-MVSNet authors'
DTU-trained weights of their released architecture (:class:`rmvsnet.models.authors.AuthorsRMVSNet`),
converted by ``scripts/convert_authors_weights.py``, and ``rmvsnet_authors_synthetic.pt``, those weights
fine-tuned on the generated scenes (``--weights authors-synthetic``); MIT licence and attribution of both in
``LICENSE.authors_dtu``.
"""

from __future__ import annotations

import copy
import io
import math
import os
import pathlib
import pickle
import re
from collections.abc import Mapping
from pathlib import Path

import numpy as np
import torch

from rmvsnet.errors import InputError

__all__ = ["CHECKPOINT_SAFE_TYPES", "NAMED_WEIGHTS", "SHIPPED", "check_state", "export_checkpoint", "load_pretrained",
           "load_state", "load_state_into", "load_weights_option", "read_weights_file", "save_weights",
           "scale_scores", "shipped_path", "weights_name"]

FORMAT = "rmvsnet-weights-v1"
SHIPPED = {"gru": "rmvsnet_gru.pt", "spatial": "rmvsnet_spatial.pt", "wta": "rmvsnet_wta.pt",
           "cnn3d": "rmvsnet_cnn3d.pt", "authors-dtu": "rmvsnet_authors_dtu.pt"}
#: models that run another's network and load its weights: the sliding-window U-Net is cnn3d's, windowed at
#: test time (as the paper did); weights of either name load into both
SAME_WEIGHTS = {"cnn3d-window": "cnn3d"}
#: names ``--weights`` takes instead of a path: shipped weights of a model that ``--regularizer`` does not name,
#: each the model it loads into and its file. ``authors-dtu``: the authors' release, converted; ``authors-synthetic``:
#: those weights fine-tuned on the generated scenes at the test regime and temperature-calibrated (its meta says how)
NAMED_WEIGHTS = {"authors-dtu": ("authors-dtu", SHIPPED["authors-dtu"]),
                 "authors-synthetic": ("authors-dtu", "rmvsnet_authors_synthetic.pt")}
# keys of the authors' PyTorch port (a plain state dict), to point at the converter
_AUTHORS_PORT_KEYS = ("feature_extractor.conv0_1.0.weight", "gru1.gate_conv.weight")
#: the types besides tensors and plain containers that a Lightning checkpoint may hold and that are safe to
#: rebuild (none runs code): paths in hyper-parameters, numpy scalars in callback states. A checkpoint of
#: ``rmvsnet fit`` holds none of them today; an older Lightning or a user callback may.
CHECKPOINT_SAFE_TYPES = (pathlib.PosixPath, pathlib.PurePosixPath, pathlib.WindowsPath, pathlib.PureWindowsPath,
                         np.dtype, np.dtypes.Float64DType, np.dtypes.Float32DType, np.dtypes.Int64DType,
                         np.dtypes.Int32DType, np.dtypes.BoolDType, np._core.multiarray.scalar)
#: how to turn a checkpoint that holds other objects into a tensors-only weights file
EXPORT_HINT = "rmvsnet export-weights --trust-pickle CKPT OUT.pt"


def weights_name(regularizer: str) -> str:
    """The model whose weights ``regularizer`` loads (itself, or :data:`SAME_WEIGHTS`'s).

    Example:
        >>> weights_name("cnn3d-window"), weights_name("gru")
        ('cnn3d', 'gru')
    """
    return SAME_WEIGHTS.get(regularizer, regularizer)


def shipped_path(regularizer: str = "gru") -> Path:
    name = weights_name(regularizer)
    return Path(__file__).with_name(SHIPPED.get(name, f"rmvsnet_{name}.pt"))


def save_weights(path: str | os.PathLike, model: torch.nn.Module, regularizer: str, meta: dict | None = None) -> None:
    """Save a model's weights atomically in the shipped format (float32, small)."""
    from rmvsnet.data.io import atomic_path

    state = {k: v.detach().float().cpu() if v.is_floating_point() else v.cpu() for k, v in model.state_dict().items()}
    buf = io.BytesIO()  # serialised in memory, written with Python's I/O: a full disk is an OSError naming `path`
    torch.save({"format": FORMAT, "regularizer": regularizer, "state_dict": state, "meta": meta or {}}, buf)
    with atomic_path(path) as tmp, open(tmp, "wb") as f:
        f.write(buf.getvalue())


def scale_scores(model: torch.nn.Module, factor: float) -> torch.nn.Module:
    """A copy of ``model`` whose scores are ``factor`` times the original's: temperature 1 / ``factor``.

    Every regularizer ends in one convolution to the score with nothing after it
    (:attr:`rmvsnet.models.DepthRegularizer.score_conv`), so multiplying that convolution's weight and bias
    by ``factor`` multiplies the logits (B, D, h, w) of every plane by exactly ``factor`` (to rounding): the
    winner of every pixel (depth, index) is unchanged and its probability becomes the winner's share of
    ``softmax(factor * scores)``. Temperature scaling (Guo et al. 2017, "On calibration of modern neural
    networks") baked into the weights: every backend reads the same weights, so none needs a change. The
    input model is not modified.

    Args:
        model: an :class:`~rmvsnet.models.RMVSNet` (any regularizer) or
            :class:`~rmvsnet.models.authors.AuthorsRMVSNet`. factor: > 0 (finite).

    Raises:
        InputError: ``factor`` is not a positive finite number, or the model has no learned scores (zncc).

    Example:
        >>> from rmvsnet.models import build_model
        >>> m = build_model("wta")
        >>> bool(torch.equal(scale_scores(m, 2.0).regularizer.net.bias, 2 * m.regularizer.net.bias))
        True
    """
    if not (isinstance(factor, (int, float)) and math.isfinite(factor) and factor > 0):
        raise InputError(f"the score factor must be a positive finite number, got {factor!r}")
    from rmvsnet.models.authors import AuthorsRMVSNet

    scaled = copy.deepcopy(model)
    net = scaled.net if isinstance(scaled, AuthorsRMVSNet) else scaled  # the release's RMVSNet core
    reg = getattr(net, "regularizer", None)
    if reg is None:
        raise InputError(f"the '{getattr(model, 'regularizer_name', type(model).__name__)}' model has no learned "
                         "scores to scale")
    conv = reg.score_conv
    with torch.no_grad():
        conv.weight.mul_(factor)
        if conv.bias is not None:
            conv.bias.mul_(factor)
    return scaled


def read_weights_file(path: str | os.PathLike, trust_pickle: bool = False):
    """The object a weights file or checkpoint holds, unpickled without running code from it.

    ``torch.load(weights_only=True)`` with :data:`CHECKPOINT_SAFE_TYPES` allowed; ``trust_pickle`` (for
    a file its owner made: ``rmvsnet export-weights --trust-pickle``) unpickles anything.

    Raises:
        InputError: the file is missing, unreadable, or needs a type that is not allowed (named).
    """
    path = Path(path)
    if not path.exists():
        raise InputError("weights file not found", path)
    try:
        if trust_pickle:
            return torch.load(path, map_location="cpu", weights_only=False)
        with torch.serialization.safe_globals(list(CHECKPOINT_SAFE_TYPES)):
            return torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as e:
        text = str(e).lower()
        found = re.search(r"GLOBAL ([\w.]+)", str(e))
        if found is None and ("weights only load failed" not in text or "unsupported operand" in text):
            # not a pickle torch.save wrote (a text file, another format): nothing was refused
            raise InputError("cannot read weights (UnpicklingError); expected an rmvsnet .pt or Lightning .ckpt",
                             path) from None
        what = f"a Python object of type {found.group(1)}" if found else "Python objects other than tensors"
        raise InputError(f"refused: the file holds {what}, and unpickling it could run code; expected tensors "
                         f"and plain containers only (if you made this checkpoint yourself, export its weights "
                         f"with: {EXPORT_HINT}, then pass OUT.pt)", path) from None
    except Exception as e:
        raise InputError(f"cannot read weights ({e.__class__.__name__}); expected an rmvsnet .pt or Lightning .ckpt",
                         path) from None


def _state_of(obj, path: Path, regularizer: str):
    if isinstance(obj, dict) and obj.get("format") == FORMAT:
        if weights_name(str(obj.get("regularizer"))) != weights_name(regularizer):
            raise InputError(f"weights are for the '{obj.get('regularizer')}' regularizer, not '{regularizer}'", path)
        if "state_dict" not in obj:
            raise InputError("rmvsnet weights file without a 'state_dict'; expected a mapping of parameter names to "
                             "tensors", path)
        return obj["state_dict"]
    if isinstance(obj, dict) and "state_dict" in obj:  # Lightning checkpoint
        hp = obj.get("hyper_parameters") if isinstance(obj.get("hyper_parameters"), Mapping) else {}
        if weights_name(str(hp.get("regularizer", regularizer))) != weights_name(regularizer):
            raise InputError(f"checkpoint is for the '{hp.get('regularizer')}' regularizer, not '{regularizer}'", path)
        sd = obj["state_dict"]
        if not isinstance(sd, Mapping):
            return sd  # check_state names what it is
        sd = {k[len("model."):]: v for k, v in sd.items() if isinstance(k, str) and k.startswith("model.")}
        if sd:
            return sd
    if isinstance(obj, dict) and all(k in obj for k in _AUTHORS_PORT_KEYS):
        raise InputError("this is the authors' PyTorch state dict, not an rmvsnet weights file; convert it with "
                         "scripts/convert_authors_weights.py, or use the shipped copy: --weights authors-dtu", path)
    if isinstance(obj, dict) and obj and all(isinstance(v, torch.Tensor) for v in obj.values()):
        return obj  # a plain state dict, torch.save(model.state_dict()); check_state checks its keys
    raise InputError("not an rmvsnet weights file or Lightning checkpoint of an rmvsnet model", path)


def load_state(path: str | os.PathLike, regularizer: str) -> dict:
    """State dict for ``regularizer`` from a weights file or a Lightning checkpoint, with clear errors.

    The file is read by :func:`read_weights_file` (no code runs); the state dict is returned unchecked:
    :func:`check_state` or :func:`load_state_into` check it against a model.
    """
    path = Path(path)
    return _state_of(read_weights_file(path), path, regularizer)


def _keys_text(keys, limit: int = 3) -> str:
    keys = sorted(keys)
    return ", ".join(keys[:limit]) + (f" ... ({len(keys)} in all)" if len(keys) > limit else "")


def check_state(state, model: torch.nn.Module, path: str | os.PathLike | None = None) -> None:
    """Check a state dict against ``model`` before loading it: a mapping of exactly the model's keys to
    tensors of the model's shapes, floating where the model's are, with finite values.

    Raises:
        InputError: one line naming ``path`` and the first problem (the keys concerned, up to three).

    Example:
        >>> m = torch.nn.Linear(2, 1)
        >>> check_state({"weight": torch.zeros(1, 2), "bias": torch.zeros(1)}, m)
        >>> check_state([1, 2], m)
        Traceback (most recent call last):
        ...
        rmvsnet.errors.InputError: the state dict is a list; expected a mapping of parameter names to tensors
    """
    if not isinstance(state, Mapping):
        raise InputError(f"the state dict is a {type(state).__name__}; expected a mapping of parameter names to "
                         "tensors", path)
    want = model.state_dict()
    bad_keys = [k for k in state if not isinstance(k, str)]
    if bad_keys:
        raise InputError(f"the state dict has non-text keys ({', '.join(map(repr, bad_keys[:3]))}); expected "
                         "parameter names", path)
    missing, unexpected = set(want) - set(state), set(state) - set(want)
    if missing or unexpected:
        parts = ([f"missing {_keys_text(missing)}"] if missing else []) + \
                ([f"unexpected {_keys_text(unexpected)}"] if unexpected else [])
        raise InputError(f"weights do not fit the '{getattr(model, 'regularizer_name', type(model).__name__)}' "
                         f"model ({'; '.join(parts)})", path)
    not_tensors = [k for k, v in state.items() if not isinstance(v, torch.Tensor)]
    if not_tensors:
        k = sorted(not_tensors)[0]
        raise InputError(f"'{k}' is a {type(state[k]).__name__}, not a tensor ({len(not_tensors)} such entries); "
                         "expected a tensor for every parameter", path)
    shapes = [k for k in want if tuple(state[k].shape) != tuple(want[k].shape)]
    if shapes:
        k = shapes[0]
        raise InputError(f"'{k}' has shape {tuple(state[k].shape)}, expected {tuple(want[k].shape)} "
                         f"({len(shapes)} entries of the wrong shape)", path)
    kinds = [k for k in want if state[k].is_floating_point() != want[k].is_floating_point()
             or state[k].is_complex()]
    if kinds:
        k = kinds[0]
        raise InputError(f"'{k}' has dtype {state[k].dtype}, expected {want[k].dtype}", path)
    for k in want:
        v = state[k]
        if v.is_floating_point() and not bool(torch.isfinite(v).all()):
            n = int((~torch.isfinite(v)).sum())
            raise InputError(f"'{k}' holds {n} non-finite values (NaN or inf) of {v.numel()}; expected finite "
                             "weights (was training diverging?)", path)


def load_state_into(model: torch.nn.Module, path: str | os.PathLike, regularizer: str) -> torch.nn.Module:
    """Load the weights at ``path`` (a weights file or Lightning checkpoint) into ``model``, checked
    (:func:`check_state`) first; returns ``model``."""
    state = load_state(path, regularizer)
    check_state(state, model, path)
    model.load_state_dict(state)
    return model


def export_checkpoint(ckpt: str | os.PathLike, out: str | os.PathLike, note: str = "",
                      trust_pickle: bool = False) -> str:
    """Write the model weights of a Lightning checkpoint as a tensors-only rmvsnet weights file.

    Without ``trust_pickle`` the checkpoint is read as every weights file is (no code runs); with it,
    it is fully unpickled: only for a file whose origin you trust. Returns a one-line summary.
    """
    from rmvsnet.models import build_model

    ckpt = Path(ckpt)
    obj = read_weights_file(ckpt, trust_pickle=trust_pickle)
    if not (isinstance(obj, dict) and "state_dict" in obj):
        raise InputError("not a Lightning checkpoint; expected a .ckpt of rmvsnet fit (a dict with 'state_dict')",
                         ckpt)
    hp = obj.get("hyper_parameters") if isinstance(obj.get("hyper_parameters"), Mapping) else {}
    reg = hp.get("regularizer", "gru")
    if not isinstance(reg, str):
        raise InputError(f"hyper_parameters.regularizer is {reg!r}; expected a regularizer name", ckpt)
    try:
        model = build_model(reg)
    except InputError as e:
        raise InputError(f"hyper_parameters.regularizer: {e.message}", ckpt) from None
    state = _state_of(obj, ckpt, reg)
    check_state(state, model, ckpt)
    model.load_state_dict(state)
    step = obj.get("global_step")
    meta = {"global_step": step if isinstance(step, int) else None,
            "epoch": obj.get("epoch") if isinstance(obj.get("epoch"), int) else None,
            "source": os.fspath(ckpt), "note": note}
    save_weights(out, model, reg, meta)
    return f"wrote {os.fspath(out)} ({reg}, step {meta['global_step']})"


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
    return load_state_into(model, p, regularizer).eval()


def _declared_model(path: Path) -> str | None:
    """The model an rmvsnet weights file or Lightning checkpoint says it holds (None for anything else)."""
    try:
        obj = read_weights_file(path)
    except InputError:
        return None  # load_state reports it
    if isinstance(obj, dict) and obj.get("format") == FORMAT:
        return obj.get("regularizer")
    hp = obj.get("hyper_parameters") if isinstance(obj, dict) and "state_dict" in obj else None
    return hp.get("regularizer") if isinstance(hp, Mapping) else None  # a Lightning checkpoint's model


def load_weights_option(regularizer: str = "gru", weights: str | None = None) -> torch.nn.Module:
    """The model that ``--regularizer`` and ``--weights`` select, in eval mode.

    ``weights`` is None (the shipped weights of ``regularizer``), a name of :data:`NAMED_WEIGHTS` (those shipped
    weights in their model; ``regularizer`` must be left at "gru") or a path; a weights file of a named
    model (the converted authors' weights, or a checkpoint of their fine-tuned model) loads as that model
    whatever ``regularizer`` says.

    Example:
        >>> load_weights_option("gru", "authors-dtu").regularizer_name
        'authors-dtu'
        >>> load_weights_option("gru", "authors-synthetic").regularizer_name
        'authors-dtu'
    """
    if weights in NAMED_WEIGHTS:
        if regularizer != "gru":
            raise InputError(f"--weights {weights} is a model of its own; leave out --regularizer {regularizer}")
        model, file = NAMED_WEIGHTS[weights]
        return load_pretrained(model, Path(__file__).with_name(file))
    if weights is not None and Path(weights).is_file():
        declared = _declared_model(Path(weights))
        if declared in {model for model, _ in NAMED_WEIGHTS.values()}:
            return load_pretrained(declared, weights)
    return load_pretrained(regularizer, weights)
