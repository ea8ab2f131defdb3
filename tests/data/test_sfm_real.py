"""`run_sfm` on real photos: DTU scan 65 (12 views, 640×480, DTU's cameras and masks; test data
beside the repository, not distributed), photos only. The SfM cameras,
after the similarity that maps their centres onto DTU's, agree with DTU's calibrated cameras. Skips when the
folder (test data, never committed) or pycolmap is absent; slow (SfM on 12 photos of 640×480).

The default pipeline is tested on one thread (repeatable), with seed 2: before the polish of the kept model
(every verified match triangulated again, a Cauchy-loss bundle adjustment) the global mapper landed 0.4-3.9°
and 0.7-15 % off between runs and seeds (seed 2: 1.44° / 5.15 %); with it, seeds 0, 1 and 2 all gave
0.40° / 0.64-0.67 % (docs/RESULTS.md)."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from rmvsnet.data.io import read_cam
from rmvsnet.geometry import camera_centers, similarity_from_points

pytest.importorskip("pycolmap")

REPO = Path(__file__).resolve().parents[2]
DTU = REPO.parent / "shared" / "realdata" / "dtu_scan65_12v"

# the target of issue #18; measured 0.40° and 0.64-0.67 % of the spread (seeds 0-2, one thread)
ROTATION_TOL_DEG = 1.0
CENTRE_TOL = 0.01

pytestmark = [pytest.mark.slow,
              pytest.mark.skipif(not (DTU / "images").is_dir(), reason=f"real photos not found at {DTU}")]


def test_sfm_on_dtu_photos_matches_the_given_cameras(tmp_path):
    from rmvsnet.pipeline.sfm import run_sfm

    photos = tmp_path / "photos"
    shutil.copytree(DTU / "images", photos)  # no cams/, no pair.txt: photos only
    rep = run_sfm(photos, tmp_path / "colmap", tmp_path / "scene", progress=lambda _: None, num_threads=1, seed=2)
    n = len(list(photos.iterdir()))
    assert rep.num_registered == n, rep.summary()
    names = json.loads((tmp_path / "scene" / "views.json").read_text())
    keys = sorted(names, key=int)
    stems = [names[k]["name"].rsplit(".", 1)[0] for k in keys]
    E_sfm = torch.from_numpy(np.stack([read_cam(tmp_path / "scene" / "cams" / f"{int(k):08d}_cam.txt").extrinsic
                                       for k in keys])).double()
    E_dtu = torch.from_numpy(np.stack([read_cam(DTU / "cams" / f"{s}_cam.txt").extrinsic for s in stems])).double()
    C_sfm, C_dtu = camera_centers(E_sfm), camera_centers(E_dtu)
    s, R, t = similarity_from_points(C_sfm[None], C_dtu[None])
    spread = float((C_dtu - C_dtu.mean(0)).norm(dim=-1).mean())
    centre_err = (s[0] * C_sfm @ R[0].T + t[0] - C_dtu).norm(dim=-1) / spread
    assert float(centre_err.max()) < CENTRE_TOL, centre_err
    # rotations after the best global rotation (R_dtu ≈ R_sfm G), gauge-free
    U, _, Vt = torch.linalg.svd((E_sfm[:, :3, :3].transpose(-1, -2) @ E_dtu[:, :3, :3]).sum(0))
    G = U @ torch.diag(torch.tensor([1.0, 1.0, float(torch.det(U @ Vt))], dtype=U.dtype)) @ Vt
    dR = E_dtu[:, :3, :3] @ (E_sfm[:, :3, :3] @ G).transpose(-1, -2)
    angle = torch.rad2deg(torch.arccos(((dR.diagonal(dim1=-2, dim2=-1).sum(-1) - 1) / 2).clamp(-1, 1)))
    assert float(angle.max()) < ROTATION_TOL_DEG, angle
