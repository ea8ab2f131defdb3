"""FeatureNet shape, weight sharing across views, input standardisation, and gradient flow."""

from __future__ import annotations

import pytest
import torch

from rmvsnet.errors import InputError
from rmvsnet.geometry import depth_hypotheses
from rmvsnet.models import RMVSNet, count_parameters, variance_cost


def test_feature_shape_and_sharing():
    torch.manual_seed(0)
    model = RMVSNet().double().eval()
    images = torch.rand(2, 3, 3, 64, 80, dtype=torch.float64)
    f = model.features(images)
    assert f.shape == (2, 3, 32, 16, 20)
    # shared weights: each view alone through the single FeatureNet gives the same features,
    # and permuting the views permutes the features
    for v in range(3):
        assert torch.allclose(f[:, v], model.feature_net(images[:, v]), atol=1e-12)
    perm = torch.tensor([2, 0, 1])
    assert torch.allclose(model.features(images[:, perm]), f[:, perm], atol=1e-12)
    assert len(list(model.feature_net.children())[0]) == 8  # the paper's eight layers


def test_features_ignore_exposure_changes():
    torch.manual_seed(0)
    model = RMVSNet().double().eval()
    images = torch.rand(1, 2, 3, 32, 32, dtype=torch.float64) * 0.5 + 0.2
    brighter = images * 1.6 + 0.1  # per-image affine exposure change
    assert torch.allclose(model.features(images), model.features(brighter), atol=1e-6)


def test_rejects_sizes_not_multiple_of_four():
    with pytest.raises(InputError, match="multiples of 4"):
        RMVSNet().features(torch.rand(1, 2, 3, 30, 32))


def test_parameter_count_matches_paper_scale():
    # features 40,120 + GRU regularizer 20,816 (computed from the layer table by hand)
    assert count_parameters(RMVSNet("gru")) == 60_936
    assert count_parameters(RMVSNet("gru").feature_net) == 40_120


@pytest.mark.parametrize("regularizer", ["gru", "spatial", "wta", "cnn3d"])
def test_gradient_reaches_every_parameter(regularizer, plane_scene):
    torch.manual_seed(0)
    model = RMVSNet(regularizer, cnn3d_base_channels=4).double().train()
    s = plane_scene
    depths = depth_hypotheses(s.depth_min, s.depth_max, 6)
    directions = ("forward", "backward")
    logits = model(s.images[:, :2], s.K[:, :2], s.E[:, :2], depths, directions)
    assert logits.shape == (2, 1, 6, 16, 20)
    target = torch.randint(0, 6, (2, 1, 16, 20))
    loss = torch.nn.functional.cross_entropy(logits.flatten(0, 1), target.flatten(0, 1))
    loss.backward()
    for name, p in model.named_parameters():
        assert p.grad is not None and float(p.grad.abs().sum()) > 0, name


def test_variance_cost_against_stacked_views(plane_scene):
    torch.manual_seed(0)
    s = plane_scene
    feats = torch.randn(1, 3, 4, 16, 20, dtype=torch.float64)
    K_feat = RMVSNet.feature_intrinsics(s.K[:, :3])
    depths = depth_hypotheses(s.depth_min, s.depth_max, 5)
    got = variance_cost(feats, K_feat, s.E[:, :3], depths)
    from rmvsnet.geometry import warp_to_planes

    views = [feats[:, 0, :, None].expand(-1, -1, 5, -1, -1)]
    for v in (1, 2):
        views.append(warp_to_planes(feats[:, v], K_feat[:, 0], s.E[:, 0], K_feat[:, v], s.E[:, v], depths)[0])
    want = torch.stack(views).var(dim=0, unbiased=False)
    assert torch.allclose(got, want, atol=1e-12)
