"""The dense photo-consistency check of SfM cameras (:mod:`rmvsnet.pipeline.sfm_photo`) on a generated scene of
objects with its true cameras: the true cameras score clearly higher than the same cameras with one view turned
by 3°, and than the mirrored configuration (every camera reflected through the world's x = 0 plane, as a
depth-reversed SfM model places them); the choice between candidates follows the score only past its margin, and
only for candidates whose cameras are far from the chosen model's."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from PIL import Image

from rmvsnet.data.io import read_cam, read_pair, read_pfm
from rmvsnet.pipeline.sfm_photo import PhotoScore, photo_consistency
from tests._rigs import one_thread  # noqa: F401  (autouse: one torch thread)

synthetic = pytest.importorskip("rmvsnet.data.synthetic")

V, SIZE, DEPTHS = 6, (128, 96), 24


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    root = synthetic.generate_scene(tmp_path_factory.mktemp("photo") / "s", seed=0, num_views=V, size=SIZE,
                                    kind="objects", gt_samples=2000)
    cams = [read_cam(root / "cams" / f"{v:08d}_cam.txt") for v in range(V)]
    images = torch.stack([torch.from_numpy(np.asarray(Image.open(root / "images" / f"{v:08d}.png").convert("RGB"),
                                                      np.float32) / 255).permute(2, 0, 1) for v in range(V)])
    K = torch.from_numpy(np.stack([c.intrinsic for c in cams])).float()
    E = torch.from_numpy(np.stack([c.extrinsic for c in cams])).float()
    ranges = []
    for v in range(V):  # the GT depths' robust range, widened as model_views widens the points' range
        d = read_pfm(root / "depths" / f"{v:08d}.pfm")
        ranges.append([np.percentile(d[d > 0], 2) / 1.25, np.percentile(d[d > 0], 98) * 1.25])
    pair = read_pair(root / "pair.txt")
    neighbours = torch.tensor([[s for s, _ in pair[v][:3]] for v in range(V)])
    return images, K, E, torch.tensor(ranges).float(), neighbours


def score(scene, E):
    images, K, _, ranges, neighbours = scene
    return photo_consistency(images, K, E, ranges, neighbours, num_depth=DEPTHS)


def test_true_cameras_score_above_a_turned_view_and_a_mirrored_configuration(scene):
    true = score(scene, scene[2])
    assert true["matched"].shape == (V,) and true["depth"].shape == (V, SIZE[1], SIZE[0])
    assert float(true["matched"].min()) > 0.6, true["matched"]  # textured objects: most pixels match
    assert float(true["consistent"].min()) > 0.4, true["consistent"]
    a = np.radians(3.0)
    turn = torch.eye(4)
    turn[1:3, 1:3] = torch.tensor([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])  # about the camera's x axis
    E = scene[2].clone()
    E[2] = turn @ E[2]  # view 2 turned about its own centre
    turned = score(scene, E)
    assert float(turned["matched"][2]) < float(true["matched"][2]) - 0.2, (turned["matched"], true["matched"])
    assert float(turned["consistent"][2]) < float(true["consistent"][2]) - 0.2
    assert float(turned["matched"].mean()) < float(true["matched"].mean()) - 0.05
    S = torch.diag(torch.tensor([-1.0, 1.0, 1.0, 1.0]))
    mirrored = score(scene, S @ scene[2] @ S)  # R → S R S (a rotation), t → S t: centres S C, depths unchanged
    assert float(mirrored["matched"].mean()) < float(true["matched"].mean()) - 0.2, mirrored["matched"]
    assert float(mirrored["consistent"].mean()) < float(true["consistent"].mean()) - 0.2
    assert bool((mirrored["matched"] < true["matched"]).all())


def test_identical_views_match_everywhere_and_a_view_without_neighbours_scores_zero():
    """Two copies of one image under one camera: every plane maps a pixel onto itself (ZNCC 1), and the winning
    depths agree between the views (all but the image's first row and column, whose samples can land a rounding
    error outside the source: 55 of 768 pixels); a view with no neighbour (-1) scores 0 on both figures."""
    torch.manual_seed(0)
    img = torch.rand(1, 3, 24, 32).expand(3, 3, 24, 32)
    K = torch.tensor([[30.0, 0, 15.5], [0, 30.0, 11.5], [0, 0, 1]]).expand(3, 3, 3)
    E = torch.eye(4).repeat(3, 1, 1)
    out = photo_consistency(img, K, E, torch.tensor([[1.0, 4.0]] * 3), torch.tensor([[1], [0], [-1]]), num_depth=8)
    border = (24 + 32 - 1) / (24 * 32)
    assert bool((out["matched"][:2] >= 1 - border).all()), out["matched"]
    assert bool((out["consistent"][:2] >= 1 - border).all()), out["consistent"]
    assert out["matched"][2] == 0 and out["consistent"][2] == 0


def test_choice_follows_the_photo_score_only_past_the_margin():
    from rmvsnet.pipeline.sfm import DISAGREE, PHOTO_MARGIN, _choose_photo

    def ps(m: float) -> PhotoScore:
        return PhotoScore({"a.png": m}, {"a.png": m}, m, m)

    far, near = [0.0, 1.0, 1.0], [0.0, DISAGREE / 2, DISAGREE / 2]  # the candidates' cameras from the choice's
    assert _choose_photo([ps(0.70), ps(0.70 + PHOTO_MARGIN / 2)], 0, far) == 0  # within the margin: keep the choice
    assert _choose_photo([ps(0.70), ps(0.70 + 2 * PHOTO_MARGIN)], 0, far) == 1
    assert _choose_photo([ps(0.70), ps(0.70 + 2 * PHOTO_MARGIN)], 0, near) == 0  # models that agree: not its call
    assert _choose_photo([ps(0.60), ps(0.70), ps(0.80)], 1, [1.0, 0.0, 1.0]) == 2  # the best, against the choice
    assert _choose_photo([ps(0.80), ps(0.70)], 1, [1.0, 0.0]) == 0
    assert _choose_photo([ps(0.80), ps(0.70)], 0, far) == 0
