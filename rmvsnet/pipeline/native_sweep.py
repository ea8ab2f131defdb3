"""The streaming sweep's step on the native CPU kernels (:mod:`rmvsnet.native`): same equations as
:meth:`rmvsnet.models.gru.GRURegularizer.step` and :func:`rmvsnet.models.cost.variance_cost`, reorganised
for a CPU (measured in ``benchmarks/flops.py``; compared with the torch path in the tests).

* Cost: :func:`native_cost` warps, samples and reduces the sources in one pass over channels-last
  features into a reused (c, h, w, C) buffer, which is the reduce conv's channels-last input as it is.
* ConvGRU: :class:`NativeGRUStep` runs every convolution on one plane (batch 1 runs faster per plane than
  a batch of planes here) in channels_last, oneDNN's native layout, with the cost's negation folded into
  the reduce weights. Each cell keeps one [x, h] buffer that both its convolutions read, so nothing is
  concatenated: the fused kernels write r ⊙ h into it after the gates' conv and the blended state after
  the candidate's conv (which is the next plane's [x, h], and the next cell's input).

Convention: the CPU only, float32 or float64, no gradients (inference).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from rmvsnet import native
from rmvsnet.geometry import plane_sweep_homographies
from rmvsnet.models.gru import GRURegularizer

__all__ = ["NativeGRUStep", "native_cost", "native_usable"]

CL = torch.channels_last


def native_usable(feats: torch.Tensor) -> bool:
    """Whether the native path can run on these features (CPU, float32/float64, no gradient, kernels built)."""
    return (feats.device.type == "cpu" and feats.dtype in (torch.float32, torch.float64)
            and not (torch.is_grad_enabled() and feats.requires_grad) and native.available())


def channels_last_view(t: torch.Tensor) -> torch.Tensor:
    """t (C, h, w) as a channels-last view (strides (1, row, C)); copies only when it is not one already."""
    C = t.shape[0]
    if t.stride(0) == 1 and t.stride(2) == C and t.stride(1) >= t.shape[2] * C:
        return t
    return t.permute(1, 2, 0).contiguous().permute(2, 0, 1)


def native_cost(
    ref: torch.Tensor, sources: list[torch.Tensor], K_ref: torch.Tensor, E_ref: torch.Tensor,
    K_srcs: list[torch.Tensor], E_srcs: list[torch.Tensor], depths: torch.Tensor, out: torch.Tensor,
    eps: float = 1e-6,
) -> torch.Tensor:
    """Variance cost of one crop on c planes into ``out``.

    Args:
        ref: (C, h, w), sources: (C, hs, ws) each, channels-last views (:func:`channels_last_view`).
        K_ref, K_srcs: (3, 3) of the crop / windows. E_ref, E_srcs: (4, 4) world→camera. depths: (c,).
        out: (≥ c, h, w, C) contiguous buffer (reused across chunks: a fresh one costs page faults).

    Returns:
        (c, C, h, w) channels-last view of ``out[:c]``.
    """
    c = depths.shape[0]
    d = depths.to(torch.float64)[None]
    Hs = torch.cat([plane_sweep_homographies(K_ref.double()[None], E_ref.double()[None], K.double()[None],
                                             E.double()[None], d) for K, E in zip(K_srcs, E_srcs, strict=True)])
    buf = out[:c]
    native.variance_cost_nhwc(ref, sources, Hs, buf, eps)
    return buf.permute(0, 3, 1, 2)


class NativeGRUStep:
    """The ConvGRU regularizer of one sweep, plane by plane, on channels-last buffers it owns (its state).

    Args:
        reg: the model's :class:`GRURegularizer` (its weights are read, not copied per plane).
        height, width: the swept crop (feature pixels). dtype: float32 or float64.

    Example:
        >>> reg = GRURegularizer().eval()
        >>> cost = torch.rand(2, 32, 6, 7)
        >>> cl = cost.contiguous(memory_format=torch.channels_last)
        >>> step = NativeGRUStep(reg, 6, 7, torch.float32)
        >>> got = torch.stack([step(cl[j : j + 1]) for j in range(2)], 1)
        >>> want, _ = reg.step_chunk(cost.transpose(0, 1)[None], reg.initial_state(cost[:1]))
        >>> bool(torch.allclose(got, want, atol=1e-5))
        True
    """

    def __init__(self, reg: GRURegularizer, height: int, width: int, dtype: torch.dtype):
        like = dict(dtype=dtype, device="cpu")

        def cl(t: torch.Tensor) -> torch.Tensor:
            return t.detach().to(**like).contiguous(memory_format=CL)

        self.reduce = (cl(-reg.reduce.weight), reg.reduce.bias.detach().to(**like), reg.reduce.padding)
        self.cells = []
        x_channels = reg.reduce.out_channels
        for cell in reg.cells:
            K = cell.hidden_channels
            self.cells.append(dict(
                K=K, X=x_channels,
                gates=(cl(cell.gates.weight), cell.gates.bias.detach().to(**like), cell.gates.padding),
                candidate=(cl(cell.candidate.weight), cell.candidate.bias.detach().to(**like),
                           cell.candidate.padding),
                xh=torch.zeros(1, x_channels + K, height, width, **like).contiguous(memory_format=CL),
                h=torch.zeros(1, K, height, width, **like).contiguous(memory_format=CL),
            ))
            x_channels = K
        self.score = (cl(reg.score.weight), reg.score.bias.detach().to(**like), reg.score.padding)

    @staticmethod
    def _conv(x: torch.Tensor, params) -> torch.Tensor:
        weight, bias, padding = params
        y = F.conv2d(x, weight, bias, padding=padding)
        return y if y.is_contiguous(memory_format=CL) else y.contiguous(memory_format=CL)

    def __call__(self, cost: torch.Tensor) -> torch.Tensor:
        """One plane: cost (1, C, h, w) channels-last → score (1, h, w); the state advances."""
        x = self._conv(cost, self.reduce)
        first = self.cells[0]
        first["xh"][:, : first["X"]].copy_(x)
        del x
        for k, cell in enumerate(self.cells):
            g = self._conv(cell["xh"], cell["gates"])
            native.gru_gates_(g, cell["h"], cell["xh"])
            c = self._conv(cell["xh"], cell["candidate"])
            nxt = self.cells[k + 1]["xh"] if k + 1 < len(self.cells) else None
            native.gru_blend_(c, g, cell["h"], cell["xh"], nxt)
            del g, c
        return self._conv(self.cells[-1]["h"], self.score)[:, 0]

    @property
    def state(self) -> list[torch.Tensor]:
        """The hidden states (1, K, h, w), channels-last (the buffers themselves)."""
        return [cell["h"] for cell in self.cells]
