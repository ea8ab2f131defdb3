"""The core install works on its own: run by ``make test-core`` with the python of a venv that holds only
``pip install rmvsnet`` (torch, kornia, numpy, pillow, tqdm) and from a folder outside the checkout, so
the installed package (with its package data) is what gets imported.

Checks: no extra is importable there (so nothing below can lean on one); the geometry against a float64
NumPy computation; the shipped GRU network's streaming inference against the softmax of its full
probability volume; the packaged configs; ``rmvsnet --version``, ``--help`` and the message naming the
``train`` extra for ``rmvsnet fit``.
Not collected by pytest (no ``test_`` prefix); ``tests/test_packaging.py`` checks the same imports in the
full environment.
"""

from __future__ import annotations

import importlib.util
import subprocess
import sys
from pathlib import Path

# the extras' top-level modules (train, sfm, pointcloud/synthetic, dev tools)
EXTRA_MODULES = ("pytorch_lightning", "lightning", "torchmetrics", "jsonargparse", "tensorboard", "pycolmap",
                 "open3d", "scipy", "skimage", "cv2", "matplotlib", "pytest")


def check_no_extras() -> None:
    present = [m for m in EXTRA_MODULES if importlib.util.find_spec(m) is not None]
    assert not present, f"the core venv holds extras: {present}"


def check_installed_package() -> None:
    import rmvsnet

    path = Path(rmvsnet.__file__).resolve()
    assert "site-packages" in path.parts, f"rmvsnet imported from {path}, not from the installed package"


def check_geometry() -> None:
    import numpy as np
    import torch

    from rmvsnet.geometry import reproject_depth

    rng = np.random.default_rng(0)
    K = np.array([[50.0, 0, 15.5], [0, 48.0, 11.5], [0, 0, 1]])
    angle = 0.2
    R = np.array([[np.cos(angle), 0, np.sin(angle)], [0, 1, 0], [-np.sin(angle), 0, np.cos(angle)]])
    E_src = np.eye(4)
    E_src[:3, :3], E_src[:3, 3] = R, [0.3, -0.1, 0.2]
    H, W = 24, 32
    depth = rng.uniform(2.0, 5.0, (H, W))
    # reference: pixel (u, v) at depth z -> z K^-1 (u, v, 1) in the reference (= world) frame -> source
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    rays = np.linalg.solve(K, np.stack([u.ravel(), v.ravel(), np.ones(H * W)]))  # (3, HW)
    cam = R @ (rays * depth.ravel()) + E_src[:3, 3:4]
    pix = K @ cam
    uv_ref = (pix[:2] / pix[2]).T.reshape(H, W, 2)

    t = lambda a: torch.from_numpy(np.asarray(a, dtype=np.float32))[None]  # noqa: E731
    uv, z = reproject_depth(t(depth), t(K), t(np.eye(4)), t(K), t(E_src))
    err = np.abs(uv[0].double().numpy() - uv_ref).max()
    assert err < 1e-3, f"reprojection differs from the float64 reference by {err} px"
    assert np.abs(z[0].double().numpy() - cam[2].reshape(H, W)).max() < 1e-4


def check_model() -> None:
    import torch

    from rmvsnet import load_pretrained
    from rmvsnet.geometry import depth_hypotheses

    torch.manual_seed(0)
    net = load_pretrained("gru").eval()  # the shipped weights: package data of the installed wheel
    images = torch.rand(1, 3, 3, 32, 48)
    K = torch.tensor([[40.0, 0, 23.5], [0, 40.0, 15.5], [0, 0, 1]]).expand(1, 3, 3, 3)
    E = torch.eye(4).repeat(1, 3, 1, 1)
    E[0, 1, 0, 3], E[0, 2, 1, 3] = 0.1, -0.1
    depths = depth_hypotheses(torch.tensor([1.0]), torch.tensor([3.0]), 8)
    out = net.infer(images, K, E, depths, chunk=3)  # streaming winner-take-all
    with torch.no_grad():
        prob = torch.softmax(net(images, K, E, depths)[0], dim=1)  # (B, D, h, w), the full volume
    best, index = prob.max(dim=1)
    assert out["depth"].shape == (1, 8, 12)
    assert torch.isfinite(out["prob"]).all()
    assert (out["index"] == index).float().mean() > 0.99, "streaming and full-volume winners differ"
    assert torch.allclose(out["prob"], best, atol=1e-5), (out["prob"] - best).abs().max()


def check_configs_and_cli() -> None:
    from rmvsnet.configs import resolve

    assert Path(resolve("synthetic")).is_file() and "site-packages" in Path(resolve("synthetic")).parts
    exe = Path(sys.executable).with_name("rmvsnet")
    version = subprocess.run([exe, "--version"], capture_output=True, text=True, check=True).stdout
    assert version.startswith("rmvsnet "), version
    help_text = subprocess.run([exe, "depth", "--help"], capture_output=True, text=True, check=True).stdout
    assert "views per reference incl. itself (range: integers 2..1024; default: 5)" in " ".join(help_text.split()), \
        help_text
    # training needs the train extra: one line naming it, exit code 2, no traceback
    r = subprocess.run([exe, "fit", "--config", "synthetic"], capture_output=True, text=True)
    assert r.returncode == 2 and "pip install 'rmvsnet[train]'" in r.stderr and "Traceback" not in r.stderr, r.stderr


if __name__ == "__main__":
    for check in (check_no_extras, check_installed_package, check_geometry, check_model, check_configs_and_cli):
        check()
        print(f"ok {check.__name__}")
    print("core install: ok")
