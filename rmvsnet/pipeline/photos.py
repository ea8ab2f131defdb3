"""Photos → fused cloud in one run: structure from motion into ``OUT/scene``, then :func:`reconstruct`.

A folder counts as photos, not a scene, when it has no ``cams/`` and no ``pair.txt`` and holds
JPEG/PNG files directly or in ``images/``. SfM (:func:`rmvsnet.pipeline.sfm.run_sfm`, COLMAP's files in
``OUT/scene/colmap``) runs once: ``OUT/scene/sfm.json``, written after the scene is complete, marks
it done, and a re-run with the same photos reuses the scene (the depth stage resumes by itself).
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import torch

from rmvsnet.data.io import write_text
from rmvsnet.data.scene import Scene
from rmvsnet.errors import InputError
from rmvsnet.pipeline.reconstruct import ReconstructOptions, ReconstructResult, reconstruct

__all__ = ["PHOTO_SUFFIXES", "PhotosResult", "find_photos", "reconstruct_photos"]

PHOTO_SUFFIXES = (".jpg", ".jpeg", ".png")
SCENE_DIR = "scene"  # OUT/scene: the scene SfM writes
DONE_FILE = "sfm.json"  # OUT/scene/sfm.json: written last, marks a completed SfM


def _has_photos(folder: Path) -> bool:
    return folder.is_dir() and any(p.is_file() and p.suffix.lower() in PHOTO_SUFFIXES and not p.name.startswith(".")
                                   for p in folder.iterdir())


def find_photos(folder: str | os.PathLike) -> Path | None:
    """The folder of photos to run SfM on, or None when ``folder`` is a scene (has ``cams/`` or
    ``pair.txt``).

    Raises:
        InputError: ``folder`` is neither a scene nor holds photos.
    """
    folder = Path(folder)
    if not folder.is_dir() or (folder / "cams").is_dir() or (folder / "pair.txt").exists():
        return None
    for d in (folder, folder / "images"):
        if _has_photos(d):
            return d
    raise InputError("no photos (.jpg/.jpeg/.png) here or in images/, and no cams/: expected a folder of "
                     "overlapping photos or a scene (images/, cams/, pair.txt)", folder)


@dataclass
class PhotosResult:
    """What :func:`reconstruct_photos` did. ``unregistered``: photos SfM found no pose for;
    ``skipped``: registered photos left out of the scene, with the reason."""

    scene_dir: Path
    num_photos: int
    num_registered: int
    reused: bool
    result: ReconstructResult
    unregistered: list[str] = field(default_factory=list)
    reasons: dict[str, str] = field(default_factory=dict)  # why SfM left each unregistered photo out
    skipped: dict[str, str] = field(default_factory=dict)

    def summary(self) -> str:
        lines = [f"not registered: {n} ({self.reasons.get(n, 'structure from motion found no pose for it')})"
                 for n in self.unregistered]
        lines += [f"left out: {n} ({why})" for n, why in self.skipped.items()]
        r = self.result
        lines.append(f"{self.num_registered}/{self.num_photos} photos registered"
                     f"{' (SfM reused)' if self.reused else ''}, {len(r.views)} views; fused {r.num_points} "
                     f"points -> {r.ply} (picture: {r.picture}; scene: {self.scene_dir})")
        return "\n".join(lines)


def _photo_names(photos: Path) -> list[str]:
    from rmvsnet.data.photos import list_images  # the listing run_sfm uses

    return list_images(photos)


def reconstruct_photos(
    photos: str | os.PathLike,
    out: str | os.PathLike,
    model: torch.nn.Module,
    opts: ReconstructOptions | None = None,
    sfm_options: dict | None = None,
    say: Callable[[str], None] | None = None,
    progress: bool = True,
) -> PhotosResult:
    """SfM on ``photos`` into ``out/scene`` (skipped when a completed one is there), then
    :func:`reconstruct` into ``out``.

    Args:
        photos: folder of overlapping photos (sub-folders allowed; :func:`find_photos` picks it).
        sfm_options: keyword arguments of :func:`rmvsnet.pipeline.sfm.run_sfm` (camera model, seed ...).
        say: called with SfM's progress lines.

    Raises:
        InputError: ``out`` lies inside ``photos`` (its images would be taken as photos), is or contains
            it (:func:`rmvsnet.data.outputs.check_output_folder`), or ``out/scene`` was made from other photos.
    """
    from rmvsnet.data.outputs import check_output_folder
    from rmvsnet.pipeline.reconstruct import RECONSTRUCT_WRITES
    from rmvsnet.pipeline.sfm import run_sfm

    photos, out = Path(photos), Path(out)
    if out.resolve().is_relative_to(photos.resolve()):
        raise InputError(f"output folder {out} is inside the photos folder; pass an -o outside it", photos)
    check_output_folder(out, inputs=[photos], writes=(SCENE_DIR, *RECONSTRUCT_WRITES))  # not a parent of it either
    names = _photo_names(photos)
    scene_dir = out / SCENE_DIR
    done = scene_dir / DONE_FILE
    reused = done.exists()
    if reused:
        try:
            info = json.loads(done.read_text())
            old = list(info["photos"])
        except (ValueError, KeyError, TypeError) as e:
            raise InputError(f"unreadable ({e.__class__.__name__}); delete it to run structure from motion again",
                             done) from None
        if old != names:
            added, gone = sorted(set(names) - set(old)), sorted(set(old) - set(names))
            raise InputError(f"made from other photos (new: {', '.join(added[:5]) or 'none'}; missing: "
                             f"{', '.join(gone[:5]) or 'none'}); pass a new -o folder", scene_dir)
    else:
        rep = run_sfm(photos, scene_dir / "colmap", scene_dir, progress=say, **(sfm_options or {}))
        info = {"photos": names, "num_registered": rep.num_registered, "unregistered": rep.unregistered,
                "reasons": rep.reasons,
                "skipped": rep.conversion.skipped, "turned_half": rep.turned_half}
        write_text(done, json.dumps(info, indent=2) + "\n")
    scene = Scene.from_folder(scene_dir)
    res = reconstruct(scene, out, model, opts, progress=progress, own_scene=True)
    return PhotosResult(scene_dir, len(names), int(info["num_registered"]), reused, res,
                        list(info["unregistered"]), dict(info["skipped"]), dict(info.get("reasons", {})))
