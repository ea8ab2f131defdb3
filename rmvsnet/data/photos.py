"""Photo files: listing a folder of photos and turning EXIF-rotated photos upright.

Cameras often store the pixels as the sensor read them and put the turn in the EXIF orientation tag;
viewers apply it, COLMAP does not, so structure from motion reads upright copies
(:func:`write_upright_photo`).
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path

from PIL import Image

from rmvsnet.data.io import atomic_path
from rmvsnet.errors import InputError

__all__ = ["EXIF_ORIENTATION", "IMAGE_FILE_SUFFIXES", "TRANSPOSING_ORIENTATIONS", "exif_orientation", "list_images",
           "write_upright_photo"]

IMAGE_FILE_SUFFIXES = (".png", ".jpg", ".jpeg", ".tif", ".tiff", ".bmp")
EXIF_ORIENTATION = 0x0112  # EXIF tag: how to turn the stored pixels upright (1 = already upright)
TRANSPOSING_ORIENTATIONS = (5, 6, 7, 8)  # orientation values that swap the stored width and height


def list_images(images_dir: Path) -> list[str]:
    """Image files under ``images_dir`` (recursively) as COLMAP-style relative posix names."""
    out = []
    for p in images_dir.rglob("*"):
        rel = p.relative_to(images_dir)
        if p.is_file() and p.suffix.lower() in IMAGE_FILE_SUFFIXES and not any(s.startswith(".") for s in rel.parts):
            out.append(rel.as_posix())
    return sorted(out)


def exif_orientation(path: Path) -> int:
    """The photo's EXIF orientation tag (1, upright, when absent or unreadable)."""
    try:
        with Image.open(path) as im:
            return int(im.getexif().get(EXIF_ORIENTATION, 1))
    except Exception:  # PIL raises many types for broken files or EXIF blocks; COLMAP reports unreadable photos
        return 1


def write_upright_photo(src: str | os.PathLike, dst: str | os.PathLike, quality: int = 95,
                        quarter_turn: bool = False) -> bool:
    """Write ``src`` to ``dst`` with its EXIF orientation applied to the pixels (atomically).

    Cameras often store pixels as the sensor read them and put the turn in the EXIF orientation tag;
    viewers apply it, COLMAP does not. A photo with a tag other than 1 is transposed
    (``PIL.ImageOps.exif_transpose``) and re-encoded in ``dst``'s format (JPEG at ``quality``); the
    orientation tag is dropped, the rest of the EXIF block (camera make, model, focal length: COLMAP's
    focal-length prior) kept. Any other photo is copied byte for byte, unless ``quarter_turn`` (a portrait
    photo among landscape ones, so that structure from motion can give them one camera): then a photo whose tag
    transposes it (5-8) is written as stored, the sensor's own orientation, the other one of its upright pixels
    (turning those back a quarter the other way would leave it upside down against the sensor, its principal
    point mirrored through the centre, for tag 8), and any other photo is turned 90° anticlockwise (which way a
    file's pixels were turned is not known).

    Returns:
        True when the pixels were turned.
    """
    from PIL import ImageOps

    src, dst = Path(src), Path(dst)
    if exif_orientation(src) == 1 and not quarter_turn:
        with atomic_path(dst) as tmp:
            shutil.copyfile(src, tmp)
        return False
    try:
        with Image.open(src) as im:
            if quarter_turn and exif_orientation(src) in TRANSPOSING_ORIENTATIONS:
                up = im.copy()  # as the sensor stored it
            else:
                up = ImageOps.exif_transpose(im)
                up.load()
                if quarter_turn:
                    up = up.transpose(Image.Transpose.ROTATE_90)
    except Exception as e:  # PIL raises many types for broken files
        raise InputError(f"unreadable photo ({e.__class__.__name__}); expected PNG/JPEG/TIFF/BMP", src) from None
    fmt = Image.registered_extensions().get(dst.suffix.lower(), "PNG")
    if fmt == "JPEG" and up.mode not in ("RGB", "L"):
        up = up.convert("RGB")
    exif = up.getexif()
    exif.pop(EXIF_ORIENTATION, None)
    up.info.pop("exif", None)
    with atomic_path(dst) as tmp:
        up.save(tmp, format=fmt, exif=exif.tobytes(), **({"quality": quality} if fmt == "JPEG" else {}))
    return True
