"""The streaming sweep's step on the native CPU kernels (:mod:`rmvsnet.native`): same equations as
:meth:`rmvsnet.models.gru.GRURegularizer.step` and :func:`rmvsnet.models.cost.variance_cost`, reorganised
for a CPU (measured in ``benchmarks/flops.py``; compared with the torch path in the tests).

* Cost: :func:`native_cost` warps, samples and reduces the sources in one pass over channels-last
  features into a reused (c, h, w, C) buffer, which is the reduce conv's channels-last input as it is.
* ConvGRU: :class:`NativeGRUStep` runs the convolutions plane by plane (batch 1 runs faster per plane than
  a batch of planes here) in channels_last, oneDNN's native layout, with the cost's negation folded into
  the reduce weights; the gates' and the state update's element-wise work is two fused kernels per cell,
  which also write the new state where the next convolutions read it (nothing is concatenated).

Convention: the CPU only, float32 or float64, no gradients (inference).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from rmvsnet import native
from rmvsnet.geometry import plane_sweep_homographies
from rmvsnet.models.gru import GRURegularizer

__all__ = ["NativeGRUStep", "channels_last_view", "native_cost", "native_usable"]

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
    """The ConvGRU regularizer of one sweep on channels-last buffers it owns (its state), plane by plane.

    A cell whose input and state widths add up to a multiple of 16 (the first: 16 + 16) keeps one [x, h]
    buffer that both its convolutions read; the fused kernels write r ⊙ h into it after the gates' conv and
    the new state after the candidate's (the next plane's [x, h]). Narrower cells (16 + 4, 4 + 1), where
    oneDNN is slow on the odd widths, convolve x and h apart (x's gates and candidate in one conv) and the
    kernels add the parts. The score conv runs once per chunk on the last cell's states.

    Args:
        reg: the model's :class:`GRURegularizer` (weights are read once, per sweep).
        height, width: the swept crop (feature pixels). dtype: float32 or float64.
        chunk: most planes per call. split: per cell, force the split (True) or concatenated (False) form.

    Example:
        >>> reg = GRURegularizer().eval()
        >>> cost = torch.rand(2, 32, 6, 7)
        >>> step = NativeGRUStep(reg, 6, 7, torch.float32, chunk=2)
        >>> got = step(cost.contiguous(memory_format=torch.channels_last))
        >>> want, _ = reg.step_chunk(cost.transpose(0, 1)[None], reg.initial_state(cost[:1]))
        >>> bool(torch.allclose(got, want, atol=1e-5))
        True
    """

    def __init__(self, reg: GRURegularizer, height: int, width: int, dtype: torch.dtype, chunk: int = 4,
                 split: list[bool] | None = None):
        like = dict(dtype=dtype, device="cpu")

        def cl(t: torch.Tensor) -> torch.Tensor:
            return t.detach().to(**like).contiguous(memory_format=CL)

        def zeros(channels: int, batch: int = 1) -> torch.Tensor:
            return torch.zeros(batch, channels, height, width, **like).contiguous(memory_format=CL)

        self.reduce = (cl(-reg.reduce.weight), reg.reduce.bias.detach().to(**like), reg.reduce.padding)
        self.cells = []
        X = reg.reduce.out_channels
        for i, cell in enumerate(reg.cells):
            K = cell.hidden_channels
            Wg, Wc = cell.gates.weight.detach(), cell.candidate.weight.detach()
            bg, bc = cell.gates.bias.detach().to(**like), cell.candidate.bias.detach().to(**like)
            pad = cell.gates.padding
            sp = (X + K) % 16 != 0 if split is None else split[i]
            c = dict(K=K, X=X, split=sp, h=zeros(K))
            if sp:  # x's gates and candidate in one conv (no bias on the h parts)
                c.update(x_conv=(cl(torch.cat([Wg[:, :X], Wc[:, :X]])), torch.cat([bg, bc]), pad),
                         gh_conv=(cl(Wg[:, X:]), None, pad), ch_conv=(cl(Wc[:, X:]), None, pad), rh=zeros(K))
            else:
                c.update(gates=(cl(Wg), bg, pad), candidate=(cl(Wc), bc, pad), xh=zeros(X + K))
            self.cells.append(c)
            X = K
        self.history = zeros(X, chunk)  # the last cell's states of a chunk, for one score conv
        self.score = (cl(reg.score.weight), reg.score.bias.detach().to(**like), reg.score.padding)
        self.chunk = chunk

    @staticmethod
    def _conv(x: torch.Tensor, params) -> torch.Tensor:
        weight, bias, padding = params
        y = F.conv2d(x, weight, bias, padding=padding)
        return y if y.is_contiguous(memory_format=CL) else y.contiguous(memory_format=CL)

    def _plane(self, x: torch.Tensor, j: int, x_next: torch.Tensor | None) -> None:
        """Plane j from its reduced cost x (1, X, h, w); ``x_next``, the next plane's, goes into the first
        cell's [x, h] buffer in the same pass as the first cell's blend (when that cell concatenates)."""
        cells = self.cells
        for k, c in enumerate(cells):
            K, X, h = c["K"], c["X"], c["h"]
            if k + 1 < len(cells) and not cells[k + 1]["split"]:
                outs = [cells[k + 1]["xh"][:, :K]]  # the next cell's input slots
            else:
                outs = []
            if k + 1 == len(cells):
                outs.append(self.history[j : j + 1])
            if c["split"]:
                xin = x if k == 0 else cells[k - 1]["h"]
                xg = self._conv(xin, c["x_conv"])  # (1, 3K): x's [r, u, candidate]
                gh = self._conv(h, c["gh_conv"])  # (1, 2K)
                native.gru_gates_(xg[:, : 2 * K], h, c["rh"], gh[:, K:], g2=gh)
                ch = self._conv(c["rh"], c["ch_conv"])
                native.gru_blend_(xg[:, 2 * K :], gh[:, K:], h, tuple(outs), c2=ch)
            else:
                xh = c["xh"]
                g = self._conv(xh, c["gates"])
                native.gru_gates_(g, h, xh[:, X:], g[:, K:])
                cand = self._conv(xh, c["candidate"])
                copy = (xh[:, :X], x_next) if k == 0 and x_next is not None else None
                native.gru_blend_(cand, g[:, K:], h, (xh[:, X:], *outs), copy=copy)

    def __call__(self, cost: torch.Tensor) -> torch.Tensor:
        """c ≤ chunk planes: cost (c, C, h, w) channels-last → scores (1, c, h, w); the state advances."""
        c = cost.shape[0]
        if c > self.chunk:
            raise ValueError(f"at most {self.chunk} planes per call, got {c}")
        first = self.cells[0]
        x = self._conv(cost[:1], self.reduce)  # (1, X, h, w)
        if not first["split"]:
            native.copy_channels_(first["xh"][:, : first["X"]], x)
        for j in range(c):
            # the next plane's reduce conv does not depend on the state: run it now, so its copy into the
            # [x, h] buffer rides on this plane's blend
            x_next = self._conv(cost[j + 1 : j + 2], self.reduce) if j + 1 < c else None
            self._plane(x, j, x_next)
            x = x_next
        return self._conv(self.history[:c], self.score)[:, 0][None]

    @property
    def state(self) -> list[torch.Tensor]:
        """The hidden states (1, K, h, w), channels-last (the buffers themselves)."""
        return [cell["h"] for cell in self.cells]
