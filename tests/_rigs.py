"""Rigs, models and fixtures shared by the engine's, tiling's and native sweep's tests."""

from __future__ import annotations

import math

import pytest
import torch

from rmvsnet.geometry import depth_at_index
from rmvsnet.models import RMVSNet
from rmvsnet.models.streaming import DEFAULT_SUBPLANE


@pytest.fixture(autouse=True)
def one_thread():
    """One torch thread for the test (results and tolerances are stated for it); restored after."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def ring_rig(num_views: int, width: int, height: int, seed: int = 0, dtype=torch.float64):
    """Smoothed random-texture images and an inward-looking rig (B = 1)."""
    g = torch.Generator().manual_seed(seed)
    noise = torch.rand(num_views, 3, height // 4, width // 4, generator=g, dtype=torch.float64)
    images = torch.nn.functional.interpolate(noise, size=(height, width), mode="bilinear", align_corners=False)
    f = 1.2 * width
    K = torch.tensor([[f, 0, (width - 1) / 2], [0, f, (height - 1) / 2], [0, 0, 1.0]], dtype=torch.float64)
    E = torch.eye(4, dtype=torch.float64).repeat(num_views, 1, 1)
    for v in range(1, num_views):
        a = 2 * math.pi * v / (num_views - 1)
        E[v, 0, 3], E[v, 1, 3] = 0.08 * math.cos(a), 0.08 * math.sin(a)
    return images[None].to(dtype), K.expand(1, num_views, 3, 3).clone().to(dtype), E[None].to(dtype)


def randomize_batchnorm(model: torch.nn.Module, seed: int = 0) -> None:
    """Non-trivial running statistics of every BatchNorm (2D and 3D), so eval-mode BatchNorm is not the identity."""
    g = torch.Generator().manual_seed(seed)
    for m in model.modules():
        if isinstance(m, torch.nn.modules.batchnorm._BatchNorm):
            m.running_mean.copy_(torch.randn(m.running_mean.shape, generator=g) * 0.1)
            m.running_var.copy_(torch.rand(m.running_var.shape, generator=g) + 0.5)


def random_model(seed: int = 0, dtype=torch.float64, **kw) -> RMVSNet:
    """Random weights, non-trivial BatchNorm statistics (eval mode is not the identity), a stronger recurrence
    than PyTorch's default init (so the GRU state matters)."""
    torch.manual_seed(seed)
    model = RMVSNet(**kw).to(dtype)
    with torch.no_grad():
        for m in model.modules():
            if isinstance(m, torch.nn.BatchNorm2d):
                m.running_mean.uniform_(-0.2, 0.2)
                m.running_var.uniform_(0.5, 1.5)
        for name, p in model.regularizer.named_parameters():
            if "cells" in name and name.endswith("weight"):
                p.mul_(2.0)
    return model.eval()


def full_volume_winner(model, images, K, E, depths, direction: str, subplane: int = DEFAULT_SUBPLANE) -> dict:
    """The independent reference: all D logits from the training pass (the whole cost volume, every plane),
    then argmax and the softmax probability of the winner, in float64, and the depth at the brute-force mean
    plane index over the winner ± ``subplane`` (:func:`window_mean_index`). ``direction`` ``"both"``: the mean
    of the forward and backward passes' logits."""
    with torch.no_grad():
        dirs = ("forward", "backward") if direction == "both" else (direction,)
        logits = model(images, K, E, depths, dirs).double().mean(0)  # (B, D, h, w), ascending depth
    prob, index = torch.softmax(logits, 1).max(1)
    return {"index": index, "prob": prob, "depth": subplane_depth(logits, depths, subplane), "logits": logits}


def window_mean_index(logits: torch.Tensor, k: int) -> torch.Tensor:
    """Per pixel, with an explicit loop over the planes: the softmax-weighted mean of the plane indices within
    ``k`` of the argmax (lowest index among ties) of logits (B, D, h, w), float64."""
    x = logits.double()
    index = x.argmax(1)
    best = x.max(1).values
    num, den = torch.zeros_like(best), torch.zeros_like(best)
    for d in range(x.shape[1]):
        w = torch.where((d - index).abs() <= k, torch.exp(x[:, d] - best), torch.zeros_like(best))
        num += w * d
        den += w
    return num / den


def subplane_depth(logits: torch.Tensor, depths: torch.Tensor, k: int = DEFAULT_SUBPLANE) -> torch.Tensor:
    """The depth (B, h, w) at :func:`window_mean_index` of logits (B, D, h, w) over ``depths`` (B, D) (k = 0:
    the winning plane's depth)."""
    return depth_at_index(depths.double(), window_mean_index(logits, k))
