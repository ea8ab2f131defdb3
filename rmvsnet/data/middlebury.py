"""Real images with dense ground truth: the Middlebury 2014 *Motorcycle* rectified pair that
scikit-image ships (``skimage.data.stereo_motorcycle()``, 741×500, GT disparity of the left view,
inf = invalid), written as a two-view scene in the plain layout.

Calibration (Middlebury 2014's calib.txt scaled to the size scikit-image ships): f = 994.978, cx = 311.193,
cy = 254.877, doffs = 31.086 (the right camera's cx is cx + doffs), baseline 193.001 mm;
depth = f·B / (d + doffs), x_R = x_L − d.
Depths are in millimetres.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from PIL import Image

from rmvsnet.data.io import CamFile, write_cam, write_image, write_pair, write_pfm

__all__ = ["MOTORCYCLE", "motorcycle_scene"]

MOTORCYCLE = {"f": 994.978, "cx": 311.193, "cy": 254.877, "doffs": 31.086, "baseline": 193.001}


def _load():
    try:
        import skimage.data
    except ImportError as e:  # pragma: no cover - dev dependency
        raise ImportError("the Motorcycle pair needs scikit-image (pip install scikit-image)") from e
    left, right, disp = skimage.data.stereo_motorcycle()
    return np.asarray(left), np.asarray(right), np.asarray(disp, dtype=np.float64)


def motorcycle_scene(out: str | Path, scale: float = 0.5, num_depth: int = 128, margin: float = 0.05) -> Path:
    """Write the Motorcycle pair as a scene: views 0 (left) and 1 (right), GT depth for view 0.

    Args:
        out: scene folder. scale: image resize factor (K follows the integer pixel-centre rule).
        num_depth: DEPTH_NUM written to the cams. margin: relative margin around the GT depth range.
    """
    out = Path(out)
    left, right, disp = _load()
    c = MOTORCYCLE
    H0, W0 = disp.shape
    valid = np.isfinite(disp) & (disp > 0)
    depth = np.where(valid, c["f"] * c["baseline"] / (np.where(valid, disp, 0) + c["doffs"]), 0.0)
    W1, H1 = round(W0 * scale), round(H0 * scale)
    W1, H1 = W1 - W1 % 4, H1 - H1 % 4  # crop to a multiple of 4 after resizing (K unchanged by the crop)
    sx = sy = scale

    def resize(img):
        im = Image.fromarray(img).resize((round(W0 * scale), round(H0 * scale)), Image.BILINEAR)
        return np.asarray(im)[:H1, :W1]

    ys = np.clip(((np.arange(H1) + 0.5) / sy - 0.5).round().astype(int), 0, H0 - 1)
    xs = np.clip(((np.arange(W1) + 0.5) / sx - 0.5).round().astype(int), 0, W0 - 1)
    gt = depth[ys][:, xs].astype(np.float32)
    z = gt[gt > 0]
    dmin, dmax = float(np.percentile(z, 0.1)) * (1 - margin), float(np.percentile(z, 99.9)) * (1 + margin)

    def K_of(cx):
        return np.array([[c["f"] * sx, 0, (cx + 0.5) * sx - 0.5], [0, c["f"] * sy, (c["cy"] + 0.5) * sy - 0.5],
                         [0, 0, 1]])

    E0 = np.eye(4)
    E1 = np.eye(4)
    E1[0, 3] = -c["baseline"]  # right camera centre at +B along x
    interval = (dmax - dmin) / (num_depth - 1)
    write_image(out / "images" / "00000000.png", resize(left))
    write_image(out / "images" / "00000001.png", resize(right))
    write_cam(out / "cams" / "00000000_cam.txt", CamFile(E0, K_of(c["cx"]), dmin, interval, num_depth, dmax))
    write_cam(out / "cams" / "00000001_cam.txt", CamFile(E1, K_of(c["cx"] + c["doffs"]), dmin, interval, num_depth,
                                                         dmax))
    write_pfm(out / "depths" / "00000000.pfm", gt)
    write_pair(out / "pair.txt", {0: [(1, 1.0)], 1: [(0, 1.0)]})
    return out
