"""Networks (nn.Modules only; no file access): R-MVSNet with its ConvGRU regularizer, the paper's
ablation regularizers (per-depth 2D CNN, WTA, MVSNet's 3D U-Net, whole or on sliding windows), the
classical ZNCC plane sweep and the authors' released architecture (``"authors-dtu"``,
:mod:`rmvsnet.models.authors`). Device and dtype follow the inputs (the module must be moved/cast to match)."""

from __future__ import annotations

from torch import nn

from rmvsnet.errors import InputError
from rmvsnet.models.authors import AuthorsRMVSNet
from rmvsnet.models.cnn3d import CostVolumeUNet3D, SlidingWindowUNet3D
from rmvsnet.models.cost import variance_cost
from rmvsnet.models.features import FeatureNet, standardize_images
from rmvsnet.models.gru import ConvGRUCell, GRURegularizer
from rmvsnet.models.regularizers import DepthRegularizer, SpatialRegularizer, WTARegularizer
from rmvsnet.models.rmvsnet import DIRECTIONS, REGULARIZERS, RMVSNet
from rmvsnet.models.streaming import StreamingWinnerTakeAll, logsumexp_update
from rmvsnet.models.zncc_sweep import ZNCCSweep

__all__ = [
    "MODEL_NAMES",
    "AuthorsRMVSNet",
    "ConvGRUCell",
    "CostVolumeUNet3D",
    "DIRECTIONS",
    "DepthRegularizer",
    "FeatureNet",
    "GRURegularizer",
    "REGULARIZERS",
    "RMVSNet",
    "SlidingWindowUNet3D",
    "SpatialRegularizer",
    "StreamingWinnerTakeAll",
    "WTARegularizer",
    "ZNCCSweep",
    "build_model",
    "count_parameters",
    "logsumexp_update",
    "standardize_images",
    "variance_cost",
]

MODEL_NAMES = (*REGULARIZERS, "zncc", AuthorsRMVSNet.regularizer_name)


def build_model(regularizer: str = "gru", **kw) -> nn.Module:
    """``RMVSNet(regularizer, **kw)`` for the learned variants, ``ZNCCSweep(**kw)`` for ``"zncc"``,
    ``AuthorsRMVSNet(**kw)`` for ``"authors-dtu"``.

    Example:
        >>> type(build_model("zncc")).__name__, build_model("wta").regularizer_name
        ('ZNCCSweep', 'wta')
    """
    if regularizer == "zncc":
        return ZNCCSweep(**kw)
    if regularizer == AuthorsRMVSNet.regularizer_name:
        return AuthorsRMVSNet(**kw)
    if regularizer not in REGULARIZERS:
        raise InputError(f"model must be one of {MODEL_NAMES}, got {regularizer!r}")
    return RMVSNet(regularizer=regularizer, **kw)


def count_parameters(model: nn.Module) -> int:
    """Number of trainable parameters.

    Example:
        >>> count_parameters(nn.Linear(3, 2))
        8
    """
    return sum(p.numel() for p in model.parameters() if p.requires_grad)
