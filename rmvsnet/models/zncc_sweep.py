"""Classical plane-sweep stereo with windowed ZNCC (the paper's non-learned baseline, Fig. 6).

For each depth plane the grayscale source images are warped onto the reference camera's plane
``z = d``, the 7×7 ZNCC against the reference is computed with the warp's validity mask, and the
scores are averaged over the source views that see the pixel. Winner-take-all streams over depth
with O(h·w) memory, like :meth:`rmvsnet.models.RMVSNet.infer`.

Confidence: ``prob`` is the winner's softmax probability of ``zncc / temperature`` over all D planes
(exact, via the same online log-sum-exp as the network), in [0, 1]. Pixels that no source sees on
any plane get the lowest score (−1) on every plane, hence a flat distribution (prob = 1/D).

Convention: as the network — images (B, N, 3, H, W) in [0, 1], view 0 the reference, K (B, N, 3, 3)
at the images' resolution, E (B, N, 4, 4) world→camera, depths (B, D) ascending. The sweep runs
at ``scale`` times the image resolution (images area-averaged, K scaled with the integer
pixel-centre rule); the default 1/4 gives outputs the size of the network's.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import nn

from rmvsnet.errors import InputError
from rmvsnet.geometry import intrinsics_scale, warp_to_planes, zncc
from rmvsnet.models.rmvsnet import check_mvs_inputs, sweep_order
from rmvsnet.models.streaming import DEFAULT_SUBPLANE, StreamingWinnerTakeAll

__all__ = ["ZNCCSweep", "to_grayscale"]

#: ITU-R BT.601 luma weights
_LUMA = (0.299, 0.587, 0.114)


def to_grayscale(images: torch.Tensor) -> torch.Tensor:
    """(*, 3, H, W) RGB → (*, 1, H, W) luma.

    Example:
        >>> to_grayscale(torch.ones(2, 3, 4, 4)).shape
        torch.Size([2, 1, 4, 4])
    """
    w = torch.tensor(_LUMA, dtype=images.dtype, device=images.device).reshape(3, 1, 1)
    return (images * w).sum(-3, keepdim=True)


class ZNCCSweep(nn.Module):
    """Windowed-ZNCC plane sweep with streaming winner-take-all (no learned parameters).

    Args:
        window: ZNCC box size (7 in the paper's baseline).
        scale: working resolution relative to the images (0.25 = the network's output size, 1 = full).
        temperature: softmax temperature of the confidence (ZNCC units).
        chunk: planes warped at once.

    Example:
        >>> sweep = ZNCCSweep(scale=1.0)
        >>> images = torch.rand(1, 2, 3, 16, 16)
        >>> K = torch.tensor([[16.0, 0, 7.5], [0, 16.0, 7.5], [0, 0, 1]]).expand(1, 2, 3, 3)
        >>> E = torch.eye(4).repeat(1, 2, 1, 1); E[0, 1, 0, 3] = 0.1
        >>> out = sweep.infer(images, K, E, torch.linspace(1, 2, 6)[None])
        >>> out["depth"].shape, bool(((out["prob"] >= 0) & (out["prob"] <= 1)).all())
        (torch.Size([1, 16, 16]), True)
    """

    def __init__(self, window: int = 7, scale: float = 0.25, temperature: float = 0.1, chunk: int = 8):
        super().__init__()
        if window < 1 or window % 2 == 0:
            raise InputError(f"ZNCC window must be a positive odd number, got {window}")
        if not 0 < scale <= 1:
            raise InputError(f"scale must be in (0, 1], got {scale}")
        if temperature <= 0:
            raise InputError(f"temperature must be positive, got {temperature}")
        self.window, self.scale, self.temperature, self.chunk = window, scale, temperature, chunk

    def _prepare(self, images: torch.Tensor, K: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Grayscale images (B, N, 1, h, w) at the working scale and their intrinsics (B, N, 3, 3)."""
        B, N, _, H, W = images.shape
        gray = to_grayscale(images.reshape(B * N, 3, H, W))
        h, w = round(H * self.scale), round(W * self.scale)
        if (h, w) != (H, W):
            if abs(h - H * self.scale) > 1e-6 or abs(w - W * self.scale) > 1e-6:
                raise InputError(f"image size {H}x{W} times scale {self.scale} must be whole pixels")
            gray = F.interpolate(gray, size=(h, w), mode="area")  # block means: pixel-centre rule holds
            K = intrinsics_scale(K, w / W, h / H)
        return gray.reshape(B, N, 1, h, w), K

    def _scores(self, gray: torch.Tensor, K: torch.Tensor, E: torch.Tensor, depths: torch.Tensor) -> torch.Tensor:
        """Mean masked ZNCC over the sources for planes ``depths`` (B, c) → (B, c, h, w)."""
        B, N, _, h, w = gray.shape
        c = depths.shape[1]
        ref = gray[:, 0].repeat_interleave(c, 0)  # (B·c, 1, h, w), plane-major within each item
        num = gray.new_zeros(B * c, h, w)
        den = gray.new_zeros(B * c, h, w)
        for v in range(1, N):
            warped, mask = warp_to_planes(gray[:, v], K[:, 0], E[:, 0], K[:, v], E[:, v], depths)
            warped = warped.transpose(1, 2).reshape(B * c, 1, h, w)
            m = mask.reshape(B * c, 1, h, w).to(gray.dtype)
            num = num + zncc(ref, warped, self.window, m) * m[:, 0]
            den = den + m[:, 0]
        score = torch.where(den > 0, num / den.clamp_min(1), torch.full_like(num, -1.0))
        return score.reshape(B, c, h, w)

    @torch.no_grad()
    def forward(
        self,
        images: torch.Tensor,
        K: torch.Tensor,
        E: torch.Tensor,
        depths: torch.Tensor,
        directions: Sequence[str] = ("forward",),
    ) -> torch.Tensor:
        """Score volume ``zncc / temperature`` (len(directions), B, D, h, w), ascending depth (the
        sweep has no direction; every entry is the same)."""
        K, E, depths = check_mvs_inputs(images, K, E, depths)
        gray, K = self._prepare(images, K)
        vol = torch.cat(
            [self._scores(gray, K, E, depths[:, s : s + self.chunk]) for s in range(0, depths.shape[1], self.chunk)], 1
        )
        return torch.stack([vol / self.temperature] * len(tuple(directions)))

    @torch.no_grad()
    def infer(
        self,
        images: torch.Tensor,
        K: torch.Tensor,
        E: torch.Tensor,
        depths: torch.Tensor,
        direction: str = "forward",
        chunk: int | None = None,
        streaming: bool | None = None,
        enable_grad: bool = False,
        subplane: int = DEFAULT_SUBPLANE,
    ) -> dict[str, torch.Tensor]:
        """Streaming winner-take-all; the same signature and outputs as :meth:`RMVSNet.infer`
        (``streaming`` and ``enable_grad`` are accepted for compatibility and ignored).

        Returns:
            dict with ``depth``, ``prob`` (softmax confidence, module docstring), ``index`` (int64),
            each (B, h, w) at the working scale.
        """
        K, E, depths = check_mvs_inputs(images, K, E, depths)
        gray, K = self._prepare(images, K)
        B, D = depths.shape
        step = self.chunk if chunk is None else chunk
        order = sweep_order(D, direction, images.device)
        acc = StreamingWinnerTakeAll(subplane)
        for s in range(0, D, step):
            idx = order[s : s + step]
            acc.update(self._scores(gray, K, E, depths[:, idx]) / self.temperature, idx)
        best, index, lse = acc.result()
        depth = acc.depth(depths)
        return {"depth": depth, "prob": torch.exp(best - lse), "index": index}
