"""What produced each view's depth maps, recorded beside them, so that a re-run reuses only maps made
from the same inputs, model and options.

``OUT/depths/{v:08d}_record.json`` is written last for a view, atomically, after its maps and cam:

- ``scene``: the scene folder (resolved); ``inputs``: per view used (the reference, then its sources
  in pair.txt order) its id and the SHA-256 of its image file and of its cam file;
- ``model``: the model's name, the SHA-256 of its weights (every tensor of its state dict: name,
  dtype, shape, bytes) and of its architecture (``repr``);
- ``options``: every option that changes the maps: D (``num_depth``, ``auto_depth``), hypothesis
  spacing, ``scale``, the refinement and its parameters. Settings that only change how the same
  result is computed (backend, device, chunk, tiles, memory budget, threads, refinement bands) are
  left out, so a re-run on another backend resumes;
- ``outputs``: the SHA-256 of every file written for the view (maps, PNGs, cam), so a map replaced
  after its record was written is not trusted either;
- ``result``: for reading only, the depth range and D the view was computed with, and the fraction
  of pixels whose winning plane is the first or last one (:func:`pinned_fraction`).

A view is reused only when its record's inputs, model and options equal the current ones and every
output still has its recorded hash (:func:`plan_view`); anything else is recomputed, with one line on
stderr saying why, except a folder holding another scene's maps (another scene folder, no image in
common), which is refused: recomputing would overwrite results the user may want to keep, and the
likelier mistake is the ``-o``.
"""

from __future__ import annotations

import hashlib
import json
import os
import warnings
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch

from rmvsnet.errors import InputError, RunNotice

__all__ = ["RECORD_FORMAT", "PINNED_WARN_FRACTION", "RunNotice", "ViewPlan", "file_digest", "model_identity",
           "notice", "notice_plans", "options_identity", "pinned_fraction", "plan_view", "record_path", "view_identity",
           "write_record"]

RECORD_FORMAT = "rmvsnet-view-record-v1"
#: a view whose winning planes are the first or last hypothesis at more than this fraction of its pixels
#: gets a warning that its depth range misses the scene: with the surface inside the range, the end planes
#: win at about 2/D of the pixels (plus the background)
PINNED_WARN_FRACTION = 0.5
#: refinement fields that change how, not what, is computed
_COMPUTE_ONLY = ("band_rows",)


def notice(message: str) -> None:
    """Emit a :class:`~rmvsnet.errors.RunNotice` (one line on stderr from the CLI)."""
    warnings.warn(message, RunNotice, stacklevel=2)


def record_path(out: str | os.PathLike, vid: int) -> Path:
    return Path(out) / "depths" / f"{vid:08d}_record.json"


def file_digest(path: str | os.PathLike, cache: dict | None = None) -> str:
    """SHA-256 (hex) of a file's bytes; ``cache`` maps paths already hashed in this run."""
    key = os.path.realpath(path)
    if cache is not None and key in cache:
        return cache[key]
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    digest = h.hexdigest()
    if cache is not None:
        cache[key] = digest
    return digest


def model_identity(model: torch.nn.Module) -> dict:
    """The model's name and the SHA-256 of its weights and its architecture.

    Example:
        >>> from rmvsnet.models import build_model
        >>> a, b = build_model("wta"), build_model("wta")
        >>> model_identity(a) == model_identity(a), model_identity(a) == model_identity(b)  # random inits differ
        (True, False)
    """
    h = hashlib.sha256()
    for name, t in sorted(model.state_dict().items()):
        t = t.detach().cpu().contiguous().reshape(-1)
        h.update(f"{name}|{t.dtype}|{tuple(t.shape)}|".encode())
        h.update(t.view(torch.uint8).numpy().tobytes() if t.numel() else b"")
    name = getattr(model, "regularizer_name", None) or type(model).__name__
    return {"name": name, "weights": h.hexdigest(), "architecture": hashlib.sha256(repr(model).encode()).hexdigest()}


def options_identity(opts) -> dict:
    """The options of a :class:`~rmvsnet.pipeline.depth.DepthOptions` that change the maps (module docstring).
    The source views (``num_views``) are part of the inputs."""
    refinement = None
    if opts.refine:
        refinement = {k: v for k, v in asdict(opts.refinement).items() if k not in _COMPUTE_ONLY}
    return {"num_depth": None if opts.auto_depth else opts.num_depth, "auto_depth": bool(opts.auto_depth),
            "inverse_depth": bool(opts.inverse_depth), "scale": float(opts.scale), "refine": bool(opts.refine),
            "refinement": refinement}


def view_identity(scene, ref: int, model_id: dict, opts, cache: dict | None = None) -> dict:
    """What a view's maps are made from: scene, inputs (images and cams of the reference and its sources),
    model and options. Reads (hashes) the image and cam files."""
    ids = [ref, *scene.source_ids(ref, opts.num_views)]
    inputs = [{"view": v, "image": file_digest(scene.views[v].image_path, cache),
               "cam": file_digest(scene.views[v].cam_path, cache)} for v in ids]
    return {"format": RECORD_FORMAT, "view": ref, "scene": os.path.realpath(scene.root), "inputs": inputs,
            "model": model_id, "options": options_identity(opts)}


@dataclass
class ViewPlan:
    """What to do with one view: ``reuse`` its maps, or compute them (``why``: the notice to print, None
    for a view never computed or interrupted; :func:`notice_plans` joins the views of one reason)."""

    view: int
    reuse: bool
    why: str | None = None
    pinned: float | None = None  # the reused record's pinned fraction


def _differences(old: dict, new: dict) -> list[str]:
    diff = []
    if old.get("model") != new["model"]:
        o, n = old.get("model") or {}, new["model"]
        diff.append(f"model {o.get('name')} -> {n['name']}" if o.get("name") != n["name"] else "other weights")
    oi, ni = old.get("inputs") or [], new["inputs"]
    if [i.get("view") for i in oi] != [i["view"] for i in ni]:
        diff.append(f"source views {[i.get('view') for i in oi][1:]} -> {[i['view'] for i in ni][1:]}")
    else:
        for o, n in zip(oi, ni, strict=True):
            for what in ("image", "cam"):
                if o.get(what) != n[what]:
                    diff.append(f"view {n['view']}'s {what} changed")
    oo, no = old.get("options") or {}, new["options"]
    for k in no:
        if oo.get(k) != no[k]:
            if k == "refinement" and oo.get(k) and no[k]:
                ks = [f for f in no[k] if oo[k].get(f) != no[k][f]]
                diff.append(", ".join(f"refinement {f} {oo[k].get(f)} -> {no[k][f]}" for f in ks))
            else:
                diff.append(f"{k} {oo.get(k)} -> {no[k]}")
    return diff


def plan_view(out: Path, ref: int, identity: dict, outputs: list[Path]) -> ViewPlan:
    """Reuse or recompute view ``ref`` (module docstring).

    Raises:
        InputError: the record in ``out`` belongs to another scene (another folder, no image in common).
    """
    path = record_path(out, ref)
    present = [p for p in outputs if p.exists()]
    if not path.exists():
        if len(present) == len(outputs):
            return ViewPlan(ref, False, f"recomputing: its maps in {out} have no record of what made "
                            "them (depths/*_record.json)")
        return ViewPlan(ref, False)  # never computed, or interrupted before its record
    try:
        old = json.loads(path.read_text())
        if not isinstance(old, dict) or old.get("format") != RECORD_FORMAT:
            raise ValueError("not an rmvsnet view record")
    except (OSError, ValueError, UnicodeDecodeError) as e:
        return ViewPlan(ref, False, f"recomputing: its record {path} is unreadable ({e.__class__.__name__})")
    old_images = {i.get("image") for i in old.get("inputs") or [] if isinstance(i, dict)}
    new_images = {i["image"] for i in identity["inputs"]}
    if old.get("scene") != identity["scene"] and not old_images & new_images:
        raise InputError(f"holds the depth maps of another scene ({old.get('scene')}, view {ref}: no image in "
                         "common); pass a new -o folder, or delete this one to recompute", out)
    diff = _differences(old, identity)
    if diff:
        return ViewPlan(ref, False, f"recomputing: its maps were made with {'; '.join(diff)}")
    recorded = old.get("outputs") or {}
    for p in outputs:
        rel = str(p.relative_to(out))
        if rel not in recorded:
            return ViewPlan(ref, False, f"recomputing: {rel} is not in its record")
        if not p.exists():
            return ViewPlan(ref, False, f"recomputing: {rel} is missing")
        if file_digest(p) != recorded[rel]:
            return ViewPlan(ref, False, f"recomputing: {rel} changed after it was written")
    pinned = (old.get("result") or {}).get("pinned_fraction")
    return ViewPlan(ref, True, pinned=pinned if isinstance(pinned, float | int) else None)


def notice_plans(plans: list[ViewPlan]) -> None:
    """One notice per reason, naming its views (``views 0, 1, 2: recomputing: ...``)."""
    by_why: dict[str, list[int]] = {}
    for p in plans:
        if p.why:
            by_why.setdefault(p.why, []).append(p.view)
    for why, views in by_why.items():
        names = ", ".join(map(str, views[:10])) + (f" and {len(views) - 10} more" if len(views) > 10 else "")
        notice(f"{'view' if len(views) == 1 else 'views'} {names}: {why}")


def write_record(out: Path, ref: int, identity: dict, outputs: list[Path], result: dict) -> None:
    """Write view ``ref``'s record (atomic), after its outputs: it names the hash of each."""
    from rmvsnet.data.io import write_text

    rec = {**identity, "outputs": {str(p.relative_to(out)): file_digest(p) for p in outputs}, "result": result}
    write_text(record_path(out, ref), json.dumps(rec, indent=1, sort_keys=True) + "\n")


def pinned_fraction(index: np.ndarray | torch.Tensor, num_depth: int, valid=None) -> float:
    """Fraction of (valid) pixels whose winning hypothesis is the first or the last of ``num_depth``:
    most of them when the depth range misses the surface (it lies all in front of or all behind the range).

    Example:
        >>> pinned_fraction(np.array([[0, 5, 9], [9, 9, 0]]), 10)
        0.8333333333333334
    """
    index = torch.as_tensor(index)
    end = (index == 0) | (index == num_depth - 1)
    if valid is not None:
        end = end[torch.as_tensor(valid)]
    return float(end.double().mean()) if end.numel() else 0.0
