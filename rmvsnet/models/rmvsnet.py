"""R-MVSNet (Yao et al., CVPR 2019): shared 2D features, variance cost on fronto-parallel planes,
a recurrent (or ablation) regularizer swept along depth, softmax over depth.

Two entry points share the weights:

* :meth:`RMVSNet.forward` (training): features and the full cost volume are computed once and the
  regularized scores ("logits") of all D planes are returned for each requested sweep direction,
  re-indexed in ascending depth order. Both directions of the recurrent regularizer run stacked
  in the batch dimension. Memory ∝ D.
* :meth:`RMVSNet.infer` (inference): streams over depth holding only O(h·w) maps (GRU states, the
  running best score and index, an online log-sum-exp), so memory does not depend on D; returns
  the winner-take-all depth and its exact softmax probability at 1/4 resolution.

Convention: images (B, N, 3, H, W) in [0, 1], view 0 the reference, H and W multiples of 4;
K (B, N, 3, 3) at the images' (full) resolution, E (B, N, 4, 4) world→camera; depths (B, D)
ascending. "forward" sweeps d_min → d_max, "backward" d_max → d_min. Cameras and depths are cast
to the images' dtype and device; the model itself must already be on them (``model.double()``).
The module does not switch train/eval mode: call ``model.eval()`` before inference (BatchNorm).
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import nn

from rmvsnet.errors import InputError
from rmvsnet.geometry import intrinsics_scale
from rmvsnet.models.cnn3d import DEFAULT_WINDOW, DEFAULT_WINDOW_STRIDE, CostVolumeUNet3D, SlidingWindowUNet3D
from rmvsnet.models.cost import variance_cost
from rmvsnet.models.features import FEATURE_STRIDE, FeatureNet
from rmvsnet.models.gru import GRURegularizer
from rmvsnet.models.regularizers import DepthRegularizer, SpatialRegularizer, WTARegularizer
from rmvsnet.models.streaming import (
    DEFAULT_SUBPLANE,
    StreamingWinnerTakeAll,
    accumulate_both_directions,
    lagged_plane_scores,
)

__all__ = ["RMVSNet", "REGULARIZERS", "DIRECTIONS", "SWEEP_DIRECTIONS", "check_mvs_inputs", "is_recurrent",
           "sweep_order"]

REGULARIZERS = ("gru", "spatial", "wta", "cnn3d", "cnn3d-window")
DIRECTIONS = ("forward", "backward")
#: what inference accepts: one sweep, or ``"both"``: the forward and backward sweeps of a recurrent
#: regularizer, each plane scored by the mean of its two scores (a non-recurrent one scores alike both ways)
SWEEP_DIRECTIONS = DIRECTIONS + ("both",)


def check_mvs_inputs(
    images: torch.Tensor, K: torch.Tensor, E: torch.Tensor, depths: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Validate the shapes of a multi-view batch and cast K, E, depths to the images' dtype/device.

    Args:
        images: (B, N, 3, H, W), N ≥ 2. K: (B, N, 3, 3). E: (B, N, 4, 4). depths: (B, D), D ≥ 1, ascending.

    Returns:
        (K, E, depths) cast.
    """
    if images.dim() != 5 or images.shape[2] != 3 or images.shape[1] < 2:
        raise InputError(f"images must have shape (B, N>=2, 3, H, W), got {tuple(images.shape)}")
    B, N = images.shape[:2]
    if tuple(K.shape) != (B, N, 3, 3):
        raise InputError(f"K must have shape (B={B}, N={N}, 3, 3), got {tuple(K.shape)}")
    if tuple(E.shape) != (B, N, 4, 4):
        raise InputError(f"E must have shape (B={B}, N={N}, 4, 4), got {tuple(E.shape)}")
    if depths.dim() != 2 or depths.shape[0] != B or depths.shape[1] < 1:
        raise InputError(f"depths must have shape (B={B}, D>=1), got {tuple(depths.shape)}")
    if depths.shape[1] > 1 and not bool((depths[:, 1:] > depths[:, :-1]).all()):
        raise InputError("depth hypotheses must be strictly ascending (index 0 = d_min)")
    like = dict(dtype=images.dtype, device=images.device)
    return K.to(**like), E.to(**like), depths.to(**like)


def is_recurrent(model: nn.Module) -> bool:
    """Whether a model's scores depend on the sweep direction (a recurrent regularizer, the ConvGRU)."""
    reg = getattr(model, "regularizer", None)
    return isinstance(reg, nn.Module) and bool(getattr(reg, "recurrent", False))


def sweep_order(num_depth: int, direction: str, device: torch.device | None = None, recurrent: bool = True,
                ) -> torch.Tensor:
    """Plane indices (D,) in the order one streaming sweep feeds them: ``direction``'s for a ``recurrent``
    regularizer; ascending for the others (their scores do not depend on the order; a windowed U-Net's
    windows do, and it was trained on ascending volumes) and for ``"both"`` (whose caller runs the second,
    backward sweep itself)."""
    if direction not in SWEEP_DIRECTIONS:
        raise InputError(f"direction must be one of {SWEEP_DIRECTIONS}, got {direction!r}")
    order = torch.arange(num_depth, device=device)
    return order.flip(0) if direction == "backward" and recurrent else order


class RMVSNet(nn.Module):
    """R-MVSNet with a selectable cost regularizer.

    Args:
        regularizer: ``"gru"`` (the paper's ConvGRU, default), ``"spatial"`` (2D CNN per depth),
            ``"wta"`` (one conv per depth), ``"cnn3d"`` (MVSNet's 3D U-Net, memory ∝ D) or ``"cnn3d-window"``
            (the same U-Net on sliding windows of depth planes, streaming; memory ∝ the window).
        feature_channels: output channels of the feature net (32).
        feature_base_channels: width of the feature net's first stage (8).
        gru_input_channels: output of the regularizer's first 2D conv (16).
        gru_hidden_channels: hidden channels of the stacked ConvGRUs ((16, 4, 1)).
        spatial_channels, spatial_layers: width and depth of the ``spatial`` variant (32, 3).
        cnn3d_base_channels: width of the 3D U-Net's first level (MVSNet: 8).
        cnn3d_window, cnn3d_stride: planes per sub-volume and step of ``cnn3d-window``
            (:class:`~rmvsnet.models.cnn3d.SlidingWindowUNet3D`; 64 and 32).
        volume_chunk: planes warped at once when building a full cost volume (bounds temporaries).

    Example:
        >>> net = RMVSNet().eval()
        >>> images = torch.rand(1, 2, 3, 16, 16)
        >>> K = torch.tensor([[16.0, 0, 7.5], [0, 16.0, 7.5], [0, 0, 1]]).expand(1, 2, 3, 3)
        >>> E = torch.eye(4).repeat(1, 2, 1, 1); E[0, 1, 0, 3] = 0.1
        >>> depths = torch.linspace(1, 2, 6)[None]
        >>> net(images, K, E, depths, ("forward", "backward")).shape
        torch.Size([2, 1, 6, 4, 4])
        >>> out = net.infer(images, K, E, depths)
        >>> out["depth"].shape, out["index"].dtype
        (torch.Size([1, 4, 4]), torch.int64)
    """

    def __init__(
        self,
        regularizer: str = "gru",
        feature_channels: int = 32,
        feature_base_channels: int = 8,
        gru_input_channels: int = 16,
        gru_hidden_channels: Sequence[int] = (16, 4, 1),
        spatial_channels: int = 32,
        spatial_layers: int = 3,
        cnn3d_base_channels: int = 8,
        volume_chunk: int = 16,
        cnn3d_window: int = DEFAULT_WINDOW,
        cnn3d_stride: int = DEFAULT_WINDOW_STRIDE,
    ):
        super().__init__()
        if regularizer not in REGULARIZERS:
            raise InputError(f"regularizer must be one of {REGULARIZERS}, got {regularizer!r}")
        if volume_chunk < 1:
            raise InputError(f"volume_chunk must be at least 1, got {volume_chunk}")
        self.regularizer_name = regularizer
        self.volume_chunk = volume_chunk
        self.feature_net = FeatureNet(feature_base_channels, feature_channels)
        self.regularizer: DepthRegularizer
        if regularizer == "gru":
            self.regularizer = GRURegularizer(feature_channels, gru_input_channels, tuple(gru_hidden_channels))
        elif regularizer == "spatial":
            self.regularizer = SpatialRegularizer(feature_channels, spatial_channels, spatial_layers)
        elif regularizer == "wta":
            self.regularizer = WTARegularizer(feature_channels)
        elif regularizer == "cnn3d":
            self.regularizer = CostVolumeUNet3D(feature_channels, cnn3d_base_channels)
        else:
            self.regularizer = SlidingWindowUNet3D(feature_channels, cnn3d_base_channels, cnn3d_window, cnn3d_stride)

    @property
    def tileable(self) -> bool:
        """Whether the engine may sweep this model in tiles: its features and scores are local (BatchNorm in
        eval mode) and the regularizer's do not depend on where a crop starts (not the 3D U-Net's); may be
        set to False (e.g. for a replaced feature net that normalises whole images)."""
        fixed = self.__dict__.get("_tileable")
        return self.regularizer.tileable if fixed is None else fixed

    @tileable.setter
    def tileable(self, value: bool) -> None:
        self.__dict__["_tileable"] = bool(value)

    @property
    def native_ok(self) -> bool:
        """Whether the native CPU kernels implement this network's equations: the paper's feature net (any
        widths) and a ConvGRU, spatial or WTA regularizer of exactly these classes (a subclass may change
        the equations)."""
        return type(self.feature_net) is FeatureNet and type(self.regularizer) in (
            GRURegularizer, SpatialRegularizer, WTARegularizer)

    # ------------------------------------------------------------------ building blocks
    def features(self, images: torch.Tensor) -> torch.Tensor:
        """(B, N, 3, H, W) → (B, N, C, H/4, W/4), the same weights for every view."""
        if images.dim() != 5:
            raise InputError(f"images must have shape (B, N, 3, H, W), got {tuple(images.shape)}")
        B, N = images.shape[:2]
        f = self.feature_net(images.reshape(B * N, *images.shape[2:]))
        return f.reshape(B, N, *f.shape[1:])

    @staticmethod
    def feature_intrinsics(K: torch.Tensor) -> torch.Tensor:
        """Full-resolution intrinsics (*, 3, 3) → intrinsics of the 1/4-resolution features."""
        return intrinsics_scale(K, 1.0 / FEATURE_STRIDE)

    def cost_volume(
        self, feats: torch.Tensor, K_feat: torch.Tensor, E: torch.Tensor, depths: torch.Tensor
    ) -> torch.Tensor:
        """Full variance volume (B, C, D, h, w), warped ``volume_chunk`` planes at a time."""
        B, _, C, h, w = feats.shape
        D = depths.shape[1]
        if torch.is_grad_enabled():
            chunks = [
                variance_cost(feats, K_feat, E, depths[:, s : s + self.volume_chunk])
                for s in range(0, D, self.volume_chunk)
            ]
            return torch.cat(chunks, 2)
        volume = feats.new_empty(B, C, D, h, w)  # filled in place: no second copy of the volume
        for s in range(0, D, self.volume_chunk):
            planes = slice(s, s + self.volume_chunk)
            volume[:, :, planes] = variance_cost(feats, K_feat, E, depths[:, planes])
        return volume

    # ------------------------------------------------------------------ training path
    def forward(
        self,
        images: torch.Tensor,
        K: torch.Tensor,
        E: torch.Tensor,
        depths: torch.Tensor,
        directions: Sequence[str] = ("forward",),
    ) -> torch.Tensor:
        """Regularized scores of all planes.

        Args:
            images: (B, N, 3, H, W). K: (B, N, 3, 3) full resolution. E: (B, N, 4, 4). depths: (B, D) ascending.
            directions: sweep directions, each ``"forward"`` or ``"backward"``.

        Returns:
            logits (len(directions), B, D, H/4, W/4), every direction in ascending depth order;
            ``softmax`` over dim 2 gives the probability volume. Non-recurrent regularizers give the
            same scores for both directions.
        """
        K, E, depths = check_mvs_inputs(images, K, E, depths)
        directions = tuple(directions)
        if not directions:
            raise InputError("at least one sweep direction is needed")
        feats = self.features(images)
        volume = self.cost_volume(feats, self.feature_intrinsics(K), E, depths)  # (B, C, D, h, w)
        B, D = depths.shape
        if not self.regularizer.recurrent:
            logits = self.regularizer(volume)  # (B, D, h, w)
            return torch.stack([logits] * len(directions))
        reg = self.regularizer
        # Both directions stacked in the batch: one GRU pass serves forward and backward. The planes
        # come from one unbind (its backward is a single stack); indexing the volume per step would
        # zero-fill a volume-sized gradient at every step (O(D²) work in backward).
        if directions == ("forward",):
            stacked = volume  # no copy of the volume (the full-volume inference baseline)
        else:
            stacked = torch.cat([volume if d == "forward" else volume.flip(2) for d in directions], 0)
        planes = stacked.unbind(2)  # D × (nd·B, C, h, w)
        state = reg.initial_state(planes[0])
        per_step = []
        for j in range(D):
            score, state = reg.step(planes[j], state)
            per_step.append(score)
        swept = torch.stack(per_step, 1).reshape(len(directions), B, D, *volume.shape[-2:])
        out = [swept[k] if d == "forward" else swept[k].flip(1) for k, d in enumerate(directions)]
        return torch.stack(out)

    # ------------------------------------------------------------------ inference path
    def infer(
        self,
        images: torch.Tensor,
        K: torch.Tensor,
        E: torch.Tensor,
        depths: torch.Tensor,
        direction: str = "forward",
        chunk: int = 1,
        streaming: bool | None = None,
        enable_grad: bool = False,
        subplane: int = DEFAULT_SUBPLANE,
    ) -> dict[str, torch.Tensor]:
        """Winner-take-all depth and its softmax probability at 1/4 resolution: the plain, differentiable
        reference (one tile, this model's own modules). Callers that ship results use the depth engine,
        :func:`rmvsnet.inference.infer` (tiles, backends), which the tests compare with this and with the
        full volume's softmax.

        Args:
            images, K, E, depths: as :meth:`forward`.
            direction: sweep direction of a recurrent regularizer, or ``"both"`` (:data:`SWEEP_DIRECTIONS`):
                each plane scored by the mean of the forward and backward sweeps' scores, here from the two
                sweeps (with ``streaming=False`` from the two full volumes of :meth:`forward`).
            chunk: planes warped per step while streaming (the GRU still runs plane by plane).
                Non-recurrent regularizers are swept d_min → d_max whatever ``direction``.
            streaming: None = stream whenever the regularizer can (not ``cnn3d``); False = build the
                full volume with :meth:`forward` (the memory baseline).
            enable_grad: keep autograd on (off by default).
            subplane: K: ``depth`` at the softmax-weighted mean plane index over the winner ± K planes
                (:class:`~rmvsnet.models.streaming.StreamingWinnerTakeAll`); 0: the winning plane's depth.

        Returns:
            dict with ``depth`` (B, h, w) (the winning plane's depth, or between planes: ``subplane``),
            ``prob`` (B, h, w) the winner's exact softmax probability over all D planes, ``index`` (B, h, w)
            int64 into ``depths`` (the winner).
        """
        if chunk < 1:
            raise InputError(f"chunk must be at least 1, got {chunk}")
        K, E, depths = check_mvs_inputs(images, K, E, depths)
        B, D = depths.shape
        stream = self.regularizer.streaming if streaming is None else streaming
        if stream and not self.regularizer.streaming:
            raise InputError(f"the {self.regularizer_name!r} regularizer needs the whole volume; use streaming=False")
        if direction not in SWEEP_DIRECTIONS:
            raise InputError(f"direction must be one of {SWEEP_DIRECTIONS}, got {direction!r}")
        both = direction == "both" and is_recurrent(self)
        one = "forward" if direction == "both" else direction  # a non-recurrent regularizer: alike both ways
        with torch.set_grad_enabled(enable_grad):
            acc = StreamingWinnerTakeAll(subplane)
            if not stream:
                logits = self.forward(images, K, E, depths, DIRECTIONS if both else (one,)).mean(0)  # (B, D, h, w)
                acc.update(logits, torch.arange(D, device=logits.device))
            else:
                if self.training:
                    feats = self.features(images)
                else:  # one view at a time: eval-mode BatchNorm gives the same result with a lower peak
                    feats = torch.stack([self.feature_net(images[:, v]) for v in range(images.shape[1])], 1)
                K_feat = self.feature_intrinsics(K)
                sweep = lambda order: self._sweep(feats, K_feat, E, depths, order, chunk)  # noqa: E731
                if not both:
                    for idx, scores in sweep(sweep_order(D, one, images.device, self.regularizer.recurrent)):
                        acc.update(scores, idx)
                else:  # forward keeping each plane's score, then backward: each plane the mean of its two
                    accumulate_both_directions(sweep, D, acc, images.device)
            best, index, lse = acc.result()
            depth = acc.depth(depths)
            return {"depth": depth, "prob": torch.exp(best - lse), "index": index}

    def _sweep(self, feats: torch.Tensor, K_feat: torch.Tensor, E: torch.Tensor, depths: torch.Tensor,
               order: torch.Tensor, chunk: int):
        """One streaming sweep over ``order``: yields (plane indices (k,), scores (B, k, h, w)) chunk by chunk (a
        regularizer that lags scores fewer planes than a chunk, the rest after the last one); feats (B, N, C, h, w),
        K_feat (B, N, 3, 3) at feature resolution."""
        reg = self.regularizer
        held: dict = {}  # the regularizer's state, from the first chunk on

        def score_chunk(planes: torch.Tensor) -> torch.Tensor:
            cost = variance_cost(feats, K_feat, E, depths[:, planes])  # (B, C, c, h, w)
            if "state" not in held:
                held["state"] = reg.initial_state(cost[:, :, 0])
            scores, held["state"] = reg.step_chunk(cost, held["state"])
            return scores

        return lagged_plane_scores(order, chunk, score_chunk,
                                   lambda: reg.finish(held["state"]) if "state" in held else None)
