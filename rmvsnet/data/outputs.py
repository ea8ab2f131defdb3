"""Where a run may write: never over, into or around its own inputs.

``rmvsnet depth SCENE -o SCENE`` would replace ``SCENE/cams/*_cam.txt`` with the cameras of the
depth maps (K at 1/4 resolution), and the next run on that scene would silently get worse. Every
command that writes an output folder calls :func:`check_output_folder` before it reads or writes
anything; it refuses (one :class:`~rmvsnet.errors.InputError` naming the output folder and why) an
output folder that

- is an input folder (the scene, its ``images/``, ``cams/``, ``depths/`` ... or a photos folder);
- contains an input (a parent of the scene: its outputs would sit beside, or over, the scene's files);
- lies inside an input folder other than a scene's root (``SCENE/cams/out``); a sub-folder of a
  scene outside its layout (``-o SCENE/rmvsnet``) is fine;
- or has an entry the run writes (``depths/``, ``cams/``, ``fused.ply`` ...) that, once symlinks are
  followed, is, holds or lies inside an input.

Paths are compared after resolving ``..`` and symlinks (:func:`os.path.realpath`).
"""

from __future__ import annotations

import os
from collections.abc import Iterable
from pathlib import Path

from rmvsnet.errors import InputError

__all__ = ["SCENE_LAYOUT", "check_output_folder", "scene_inputs"]

#: the folders and files of the scene layouts rmvsnet reads (plain, BlendedMVS, DTU training): a scene's
#: outputs may never go in or over them
SCENE_LAYOUT = ("images", "cams", "depths", "masks", "pair.txt", "blended_images", "rendered_depth_maps",
                "Rectified", "Cameras", "Depths")


def _real(path: str | os.PathLike) -> Path:
    return Path(os.path.realpath(os.path.abspath(os.fspath(path))))


def _inside(p: Path, folder: Path) -> bool:
    return p != folder and p.is_relative_to(folder)


def scene_inputs(scene) -> tuple[list[Path], list[Path]]:
    """The input roots and input paths of a scene, for :func:`check_output_folder`.

    Args:
        scene: a :class:`rmvsnet.data.scene.Scene`, or the path of a scene folder (nothing is read: its
            layout entries, :data:`SCENE_LAYOUT`, stand for the files).

    Returns:
        (roots, inputs): the scene folder; every file the scene reads (images, cams, pair.txt, GT
        depths and masks), their folders, and the layout entries of the scene folder.
    """
    if isinstance(scene, str | os.PathLike):
        root = Path(scene)
        return [root], [root / n for n in SCENE_LAYOUT]
    root = Path(scene.root)
    files = [Path(scene.pair_path)]
    for v in scene.views.values():
        files += [Path(p) for p in (v.image_path, v.cam_path, v.depth_path, v.mask_path) if p is not None]
    real_root = _real(root)
    folders = {p.parent for p in files if _real(p.parent) != real_root}
    return [root], [root / n for n in SCENE_LAYOUT] + sorted(folders) + files


def check_output_folder(out: str | os.PathLike, roots: Iterable[str | os.PathLike] = (),
                        inputs: Iterable[str | os.PathLike] = (), writes: Iterable[str] = (),
                        own: Iterable[str | os.PathLike] = ()) -> None:
    """Refuse an output folder that would write over, into or around the run's inputs (module docstring).

    Args:
        out: the output folder (need not exist).
        roots: input folders (a scene) that ``out`` may neither be nor contain, though a sub-folder of one
            outside ``inputs`` may hold the outputs.
        inputs: input files and folders: ``out`` may neither be, contain nor lie inside one.
        writes: the names the run writes directly in ``out``; each, symlinks followed, must neither be,
            contain nor lie inside an input (nor be a root).
        own: folders that the same run creates inside ``out`` and then reads (the scene that structure from
            motion writes into ``OUT/scene``): inputs in them are exempt.

    Raises:
        InputError: naming ``out`` and the input it would write over.

    Example:
        >>> import tempfile, pathlib
        >>> s = pathlib.Path(tempfile.mkdtemp()) / "scene"
        >>> check_output_folder(s / "rmvsnet", *scene_inputs(s), writes=("depths", "cams"))  # a sub-folder: fine
        >>> try:
        ...     check_output_folder(s / ".." / "scene", *scene_inputs(s), writes=("depths", "cams"))
        ... except InputError as e:
        ...     print(e.message.split(";")[0])
        is the input scene folder
    """
    o = _real(out)
    exempt = [_real(p) for p in own]

    def mine(p: Path) -> bool:
        return any(p == e or p.is_relative_to(e) for e in exempt)

    def refuse(why: str) -> None:
        raise InputError(f"{why}; rmvsnet never writes over its inputs: pass an -o folder outside them "
                         "(e.g. a new folder, or a sub-folder of the scene such as SCENE/rmvsnet)", out)

    real_roots = [r for r in map(_real, roots) if not mine(r)]
    real_inputs = [i for i in map(_real, inputs) if not mine(i)]
    for r in real_roots:
        if o == r:
            refuse("is the input scene folder")
        if _inside(r, o):
            refuse(f"contains the input scene folder {r}")
    for i in real_inputs:
        kind = "folder" if i.is_dir() else "file"
        if o == i:
            refuse(f"is the input {kind} {i}")
        if _inside(o, i):
            refuse(f"lies inside the input folder {i}")
        if _inside(i, o):
            refuse(f"contains the input {kind} {i}")
    for name in writes:
        w = _real(o / name)
        for i in real_inputs:
            if w == i or _inside(w, i) or _inside(i, w):
                refuse(f"its {name} would write over the input {i}")
        for r in real_roots:
            if w == r:
                refuse(f"its {name} is the input scene folder {r}")
