"""The R-MVSNet authors' released network (their TensorFlow code, DTU-trained), written for our cost,
streaming sweep and CLI so their weights (``rmvsnet depth --weights authors-dtu``) run here.

It differs from the paper's supplementary table (:mod:`rmvsnet.models.features`, :mod:`rmvsnet.models.gru`):

* Features: a small U-Net ("UNetDS2GN") with GroupNorm (one group per 8 channels) instead of BatchNorm;
  four stride-2 stages down to 1/16, four transposed-conv stages back up with skip connections, then
  two 5×5 stride-2 stages to 32 channels at 1/4 resolution (:class:`UNetFeatureNet`).
* Regularizer: three ConvGRU cells 32 → 16 → 4 → 2 hidden channels applied directly to the negated
  variance cost (no 32 → 16 reduce conv), GroupNorm with one group on each gate and on the candidate,
  then a 3×3 score conv 2 → 1 (:class:`AuthorsGRURegularizer`).
* Every convolution pads as TensorFlow's ``'SAME'`` does: for a stride-2 layer the extra row/column
  goes at the bottom/right (:func:`same_padding`); a transposed conv is the exact adjoint of such a
  stride-2 conv, i.e. its full output cropped to twice the input size at the top/left.

Convention: images (B, N, 3, H, W) in [0, 1] (RGB, see :class:`UNetFeatureNet`), H and W multiples
of 4; each image is standardised per channel by its own mean and std inside the model, then padded
with zeros (its mean) at the bottom/right to a multiple of 16 for the U-Net, and the features cropped
back to (H/4, W/4), so K needs no change; the features' intrinsics are K × 1/4 as the release's
(:func:`release_feature_intrinsics`), not the project's pixel-centre rule. Cameras, depths, directions and outputs as
:class:`rmvsnet.models.rmvsnet.RMVSNet`, whose training pass and streaming inference this model reuses.

Its one-group GroupNorm normalises each whole depth plane and the standardisation each whole image:
a tile sees other statistics than the whole image, so the model runs untiled (``tileable = False``).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import nn

from rmvsnet.errors import InputError
from rmvsnet.models.regularizers import DepthRegularizer
from rmvsnet.models.rmvsnet import RMVSNet
from rmvsnet.models.streaming import DEFAULT_SUBPLANE

__all__ = [
    "AuthorsGRURegularizer",
    "AuthorsRMVSNet",
    "GNConvGRUCell",
    "SameConv2d",
    "SameConvTranspose2d",
    "UNetFeatureNet",
    "release_feature_intrinsics",
    "same_padding",
    "standardize_per_channel",
]

#: the U-Net's coarsest level is 1/16 of the image
UNET_MULTIPLE = 16


def same_padding(size: int, kernel: int, stride: int) -> tuple[int, int]:
    """TensorFlow 'SAME' padding (before, after) of one axis: output ``ceil(size / stride)``,
    total ``max((out − 1)·stride + kernel − size, 0)``, the odd pixel after.

    Example:
        >>> same_padding(8, 3, 2), same_padding(8, 5, 2), same_padding(8, 3, 1)
        ((0, 1), (1, 2), (1, 1))
    """
    out = math.ceil(size / stride)
    total = max((out - 1) * stride + kernel - size, 0)
    return total // 2, total - total // 2


class SameConv2d(nn.Conv2d):
    """``nn.Conv2d`` with TensorFlow 'SAME' padding: (B, C, H, W) → (B, C', ceil(H/s), ceil(W/s)).

    Example:
        >>> SameConv2d(3, 4, 5, stride=2)(torch.rand(1, 3, 10, 7)).shape
        torch.Size([1, 4, 5, 4])
    """

    def __init__(self, in_channels: int, out_channels: int, kernel_size: int = 3, stride: int = 1, bias: bool = False):
        super().__init__(in_channels, out_channels, kernel_size, stride, padding=0, bias=bias)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        (kh, kw), (sh, sw) = self.kernel_size, self.stride
        top, bottom = same_padding(x.shape[-2], kh, sh)
        left, right = same_padding(x.shape[-1], kw, sw)
        if top == bottom and left == right:  # symmetric: let the convolution pad
            return F.conv2d(x, self.weight, self.bias, self.stride, (top, left))
        return F.conv2d(F.pad(x, (left, right, top, bottom)), self.weight, self.bias, self.stride)


class SameConvTranspose2d(nn.ConvTranspose2d):
    """TensorFlow's ``conv2d_transpose(padding='SAME')``: (B, C, h, w) → (B, C', s·h, s·w), the adjoint
    of :class:`SameConv2d` (same kernel, stride) applied to an (s·h, s·w) map.

    The full transposed convolution ((h − 1)·s + k rows) is cropped to s·h rows starting at the SAME
    conv's top padding (0 for k = 3, s = 2): the surplus row/column is dropped at the bottom/right.

    Example:
        >>> SameConvTranspose2d(4, 2, 3, stride=2)(torch.rand(1, 4, 5, 6)).shape
        torch.Size([1, 2, 10, 12])
    """

    def __init__(self, in_channels: int, out_channels: int, kernel_size: int = 3, stride: int = 2, bias: bool = False):
        super().__init__(in_channels, out_channels, kernel_size, stride, padding=0, bias=bias)

    def forward(self, x: torch.Tensor) -> torch.Tensor:  # type: ignore[override]
        (kh, kw), (sh, sw) = self.kernel_size, self.stride
        H, W = x.shape[-2] * sh, x.shape[-1] * sw
        top, _ = same_padding(H, kh, sh)
        left, _ = same_padding(W, kw, sw)
        full = F.conv_transpose2d(x, self.weight, self.bias, self.stride)  # (B, C', (h-1)s+k, (w-1)s+k)
        return full[..., top : top + H, left : left + W]


def _groups(channels: int) -> int:
    return max(1, channels // 8)  # the release's GroupNorm: 8 channels per group


class ConvGNReLU(nn.Module):
    """SAME conv (no bias) → GroupNorm (8 channels a group) → ReLU; ``transposed`` doubles the size."""

    def __init__(self, in_channels: int, out_channels: int, kernel_size: int = 3, stride: int = 1,
                 transposed: bool = False):
        super().__init__()
        conv = SameConvTranspose2d if transposed else SameConv2d
        self.conv = conv(in_channels, out_channels, kernel_size, stride)
        self.norm = nn.GroupNorm(_groups(out_channels), out_channels)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.relu(self.norm(self.conv(x)))


def _stage(c_in: int, c_out: int, n: int, kernel: int = 3, stride: int = 1) -> nn.Sequential:
    """A (kernel, stride) block c_in → c_out followed by n − 1 3×3 blocks c_out → c_out."""
    return nn.Sequential(ConvGNReLU(c_in, c_out, kernel, stride), *[ConvGNReLU(c_out, c_out) for _ in range(n - 1)])


class _UpStage(nn.Module):
    """Transposed conv ×2 → concatenate [upsampled, skip] → two 3×3 blocks."""

    def __init__(self, c_in: int, c_out: int):
        super().__init__()
        self.up = ConvGNReLU(c_in, c_out, 3, 2, transposed=True)
        self.fuse = _stage(2 * c_out, c_out, 2)

    def forward(self, x: torch.Tensor, skip: torch.Tensor) -> torch.Tensor:
        return self.fuse(torch.cat([self.up(x), skip], 1))


def standardize_per_channel(images: torch.Tensor, eps: float = 1e-8) -> torch.Tensor:
    """``(x − mean) / (std + eps)`` per image and channel over its pixels (the release's "centre image").

    Args:
        images: (*, C, H, W).

    Example:
        >>> x = standardize_per_channel(torch.rand(2, 3, 8, 8) * torch.tensor([1.0, 0.2, 5.0])[:, None, None])
        >>> bool(x.mean((-2, -1)).abs().max() < 1e-5), bool((x.std((-2, -1), unbiased=False) - 1).abs().max() < 1e-5)
        (True, True)
    """
    mean = images.mean(dim=(-2, -1), keepdim=True)
    std = images.var(dim=(-2, -1), keepdim=True, unbiased=False).sqrt()
    return (images - mean) / (std + eps)


class UNetFeatureNet(nn.Module):
    """The release's "UNetDS2GN": image (B, 3, H, W) → 32-channel features (B, 32, H/4, W/4).

    Levels (channels, resolution), every block Conv → GroupNorm → ReLU, 3×3 unless said:
    ``full`` 3 → 8 → 8 (1); ``down1..4`` on the image: a stride-2 block then two blocks, 16 (1/2),
    32 (1/4), 64 (1/8), 128 (1/16); ``up3..0`` each a transposed conv ×2 joined with the encoder map
    of its size: 64 (1/8), 32 (1/4), 16 (1/2), 8 (1); ``head`` 5×5 stride 2 → 16 (1/2), two blocks,
    5×5 stride 2 → 32 (1/4), one block, and a plain 3×3 conv 32 → 32 (no bias, no norm).

    The weights were trained on images read by OpenCV (BGR order): with ``bgr`` (default) the RGB input is
    flipped to BGR first. On four real DTU photos (scan 65, 640×480, D = 192) BGR covered 0.723 of the
    object masks with probability ≥ 0.3 and RGB 0.716 (higher in 3 of 4 views); on a generated scene the
    two scored alike (colours there are random).
    H, W must be multiples of 4; they are zero-padded (after standardisation) at the bottom/right to
    multiples of 16 and the output cropped, so feature pixel (i, j) keeps its place.

    Example:
        >>> UNetFeatureNet()(torch.rand(2, 3, 24, 40)).shape
        torch.Size([2, 32, 6, 10])
    """

    def __init__(self, base_channels: int = 8, out_channels: int = 32, bgr: bool = True):
        super().__init__()
        c = base_channels
        self.bgr = bgr
        self.out_channels = out_channels
        self.full = _stage(3, c, 2)  # (8, H, W)
        self.down1 = _stage(3, 2 * c, 3, stride=2)  # (16, H/2, W/2)
        self.down2 = _stage(2 * c, 4 * c, 3, stride=2)  # (32, H/4, W/4)
        self.down3 = _stage(4 * c, 8 * c, 3, stride=2)  # (64, H/8, W/8)
        self.down4 = _stage(8 * c, 16 * c, 3, stride=2)  # (128, H/16, W/16)
        self.up3 = _UpStage(16 * c, 8 * c)  # (64, H/8, W/8)
        self.up2 = _UpStage(8 * c, 4 * c)  # (32, H/4, W/4)
        self.up1 = _UpStage(4 * c, 2 * c)  # (16, H/2, W/2)
        self.up0 = _UpStage(2 * c, c)  # (8, H, W)
        self.head = nn.Sequential(
            *_stage(c, 2 * c, 3, kernel=5, stride=2),  # (16, H/2, W/2)
            *_stage(2 * c, 4 * c, 2, kernel=5, stride=2),  # (32, H/4, W/4)
            SameConv2d(4 * c, out_channels, 3),
        )

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        """(B, 3, H, W) in [0, 1], H and W multiples of 4 → (B, out_channels, H/4, W/4)."""
        if images.dim() != 4 or images.shape[1] != 3:
            raise InputError(f"images must have shape (B, 3, H, W), got {tuple(images.shape)}")
        H, W = images.shape[-2:]
        if H % 4 or W % 4:
            raise InputError(f"image height and width must be multiples of 4, got {H}x{W}")
        x = standardize_per_channel(images.flip(1) if self.bgr else images)
        x = F.pad(x, (0, -W % UNET_MULTIPLE, 0, -H % UNET_MULTIPLE))  # zeros = the mean, bottom/right
        f0 = self.full(x)
        f1 = self.down1(x)
        f2 = self.down2(f1)
        f3 = self.down3(f2)
        f4 = self.down4(f3)
        u = self.up3(f4, f3)
        u = self.up2(u, f2)
        u = self.up1(u, f1)
        u = self.up0(u, f0)
        return self.head(u)[..., : H // 4, : W // 4]


class GNConvGRUCell(nn.Module):
    """ConvGRU cell with one-group GroupNorm on both gates and on the candidate (the release's cell).

    ``r, u = σ(GN_r(g_r)), σ(GN_u(g_u))`` with ``[g_r, g_u] = conv_g([x, h])``;
    ``c = tanh(GN_c(conv_c([x, r ⊙ h])))``; ``h' = u ⊙ h + (1 − u) ⊙ c``; ``h = 0`` before the first plane.

    Args:
        in_channels, hidden_channels: of x and h. kernel_size: odd, 'same' padding.

    Example:
        >>> cell = GNConvGRUCell(4, 2)
        >>> x = torch.rand(1, 4, 6, 6)
        >>> cell(x, cell.initial_state(x)).shape
        torch.Size([1, 2, 6, 6])
    """

    def __init__(self, in_channels: int, hidden_channels: int, kernel_size: int = 3):
        super().__init__()
        pad = kernel_size // 2
        self.hidden_channels = hidden_channels
        self.gates = nn.Conv2d(in_channels + hidden_channels, 2 * hidden_channels, kernel_size, padding=pad)
        self.reset_norm = nn.GroupNorm(1, hidden_channels)
        self.update_norm = nn.GroupNorm(1, hidden_channels)
        self.candidate = nn.Conv2d(in_channels + hidden_channels, hidden_channels, kernel_size, padding=pad)
        self.candidate_norm = nn.GroupNorm(1, hidden_channels)

    def initial_state(self, x: torch.Tensor) -> torch.Tensor:
        """Zero state (B, hidden, h, w) like ``x`` (B, C, h, w)."""
        return x.new_zeros(x.shape[0], self.hidden_channels, *x.shape[-2:])

    def forward(self, x: torch.Tensor, h: torch.Tensor) -> torch.Tensor:
        """x (B, in, h, w), h (B, hidden, h, w) → new state (B, hidden, h, w)."""
        g_r, g_u = self.gates(torch.cat([x, h], 1)).chunk(2, dim=1)
        r = torch.sigmoid(self.reset_norm(g_r))
        u = torch.sigmoid(self.update_norm(g_u))
        c = torch.tanh(self.candidate_norm(self.candidate(torch.cat([x, r * h], 1))))
        return u * h + (1 - u) * c


class AuthorsGRURegularizer(DepthRegularizer):
    """The release's recurrent regularizer: negated cost (B, 32, h, w) per plane → GRU cells
    (16, 4, 2) → 3×3 conv → score (B, h, w).

    Example:
        >>> AuthorsGRURegularizer()(torch.rand(1, 32, 5, 8, 8)).shape
        torch.Size([1, 5, 8, 8])
    """

    recurrent = True

    def __init__(self, in_channels: int = 32, hidden_channels: Sequence[int] = (16, 4, 2), kernel_size: int = 3):
        super().__init__()
        cells, c_in = [], in_channels
        for c_h in hidden_channels:
            cells.append(GNConvGRUCell(c_in, c_h, kernel_size))
            c_in = c_h
        self.cells = nn.ModuleList(cells)
        self.score = nn.Conv2d(c_in, 1, kernel_size, padding=kernel_size // 2)

    @property
    def score_conv(self) -> nn.Module:
        return self.score

    def initial_state(self, cost: torch.Tensor) -> list[torch.Tensor]:
        return [cell.initial_state(cost) for cell in self.cells]

    def step(self, cost: torch.Tensor, state: list[torch.Tensor]) -> tuple[torch.Tensor, list[torch.Tensor]]:
        x = -cost  # low variance → high score
        new_state = []
        for cell, h in zip(self.cells, state, strict=True):
            x = cell(x, h)
            new_state.append(x)
        return self.score(x)[:, 0], new_state


def release_feature_intrinsics(K: torch.Tensor) -> torch.Tensor:
    """Intrinsics of the 1/4-resolution features as the release trained its weights: fx, fy, cx, cy × 1/4.

    (The project's :func:`rmvsnet.geometry.intrinsics_scale` maps c → (c + 0.5)/4 − 0.5 instead; with these
    weights the release's rule scores better: 0.50 and 0.53 vs 0.45 and 0.50 within 1 % of the range on two
    320×256 ring scenes, seeds 60001-60002, D = 96. Depth pixel k then describes the ray through image
    pixel 4k, where the cams ``rmvsnet depth`` writes (project rule) put it at 4k + 1.5.)

    Example:
        >>> release_feature_intrinsics(torch.tensor([[100.0, 0, 64], [0, 100.0, 48], [0, 0, 1]]))[:2].tolist()
        [[25.0, 0.0, 16.0], [0.0, 25.0, 12.0]]
    """
    if K.shape[-2:] != (3, 3):
        raise InputError(f"K must have shape (*, 3, 3), got {tuple(K.shape)}")
    scale = K.new_tensor([0.25, 0.25, 1.0])[:, None]
    return K * scale


class _ReleaseCore(RMVSNet):
    """RMVSNet's cost, training pass and streaming sweep over the release's feature net and regularizer."""

    tileable = False

    def __init__(self, volume_chunk: int, bgr: bool):
        super().__init__("wta", volume_chunk=volume_chunk)  # the cheapest parts; both are replaced
        self.feature_net = UNetFeatureNet(bgr=bgr)
        self.regularizer = AuthorsGRURegularizer(self.feature_net.out_channels)
        self.regularizer_name = AuthorsRMVSNet.regularizer_name

    @staticmethod
    def feature_intrinsics(K: torch.Tensor) -> torch.Tensor:
        return release_feature_intrinsics(K)


class AuthorsRMVSNet(nn.Module):
    """R-MVSNet as the authors released it (:class:`UNetFeatureNet` + :class:`AuthorsGRURegularizer`).

    The variance cost, the training pass and the streaming winner-take-all are
    :class:`~rmvsnet.models.rmvsnet.RMVSNet`'s, held in ``self.net`` with this feature net, regularizer
    and :func:`release_feature_intrinsics`; :meth:`forward` and :meth:`infer` take and return what
    RMVSNet's do. It is not an ``RMVSNet`` itself and exposes no ``feature_net``/``regularizer`` of its
    own (they are ``net.feature_net``, ``net.regularizer``): callers that tile or sweep the paper's network
    with other kernels call :meth:`infer`, which keeps the release's intrinsics rule.

    Args:
        volume_chunk: planes warped at once when a full cost volume is built (training pass).
        bgr: feed the feature net BGR, the release's OpenCV order (default), instead of RGB.

    Example:
        >>> net = AuthorsRMVSNet().eval()
        >>> images = torch.rand(1, 2, 3, 16, 16)
        >>> K = torch.tensor([[16.0, 0, 7.5], [0, 16.0, 7.5], [0, 0, 1]]).expand(1, 2, 3, 3)
        >>> E = torch.eye(4).repeat(1, 2, 1, 1); E[0, 1, 0, 3] = 0.1
        >>> depths = torch.linspace(1, 2, 6)[None]
        >>> net(images, K, E, depths, ("forward", "backward")).shape
        torch.Size([2, 1, 6, 4, 4])
        >>> sorted(net.infer(images, K, E, depths))
        ['depth', 'index', 'prob']
    """

    #: one-group GroupNorm over whole depth planes and whole-image standardisation: never tiled
    tileable = False
    regularizer_name = "authors-dtu"

    def __init__(self, volume_chunk: int = 16, bgr: bool = True):
        super().__init__()
        self.net = _ReleaseCore(volume_chunk, bgr)

    def forward(self, images: torch.Tensor, K: torch.Tensor, E: torch.Tensor, depths: torch.Tensor,
                directions: Sequence[str] = ("forward",)) -> torch.Tensor:
        """images (B, N, 3, H, W), K (B, N, 3, 3), E (B, N, 4, 4), depths (B, D) ascending →
        logits (len(directions), B, D, H/4, W/4) in ascending depth order (see ``RMVSNet.forward``)."""
        return self.net(images, K, E, depths, directions)

    def infer(self, images: torch.Tensor, K: torch.Tensor, E: torch.Tensor, depths: torch.Tensor,
              direction: str = "forward", chunk: int = 1, enable_grad: bool = False,
              subplane: int = DEFAULT_SUBPLANE) -> dict[str, torch.Tensor]:
        """Streaming winner-take-all: ``depth``, ``prob`` (exact softmax of the winner), ``index`` (int64),
        each (B, H/4, W/4); memory independent of D (see ``RMVSNet.infer``)."""
        return self.net.infer(images, K, E, depths, direction=direction, chunk=chunk, enable_grad=enable_grad,
                              subplane=subplane)
