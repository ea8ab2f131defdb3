"""The native backend's pieces (:mod:`rmvsnet.native`): the fused plane-sweep cost and the ConvGRU step,
the same equations as :meth:`rmvsnet.models.gru.GRURegularizer.step` and
:func:`rmvsnet.models.cost.variance_cost`, reorganised for a CPU (measured in ``benchmarks/flops.py``;
compared with the torch backend in the tests).

* Cost: :func:`native_cost` warps, samples and reduces the sources in one pass over channels-last
  features into a reused (c, h, w, C) buffer, which is the reduce conv's channels-last input as it is.
* ConvGRU: :class:`NativeGRUStep` runs the convolutions plane by plane (batch 1 runs faster per plane than
  a batch of planes here), channels-last, with the cost's negation folded into the reduce weights: the
  wide ones by Winograd F(4×4, 3×3) with the gates' and the blend's element-wise work in their output
  transforms, the narrow cells on planar maps. It reads the weights through
  :meth:`rmvsnet.models.gru.GRURegularizer.conv_weights`.

Convention: the CPU only, float32 or float64, no gradients (inference).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from rmvsnet import native
from rmvsnet.geometry import plane_sweep_homographies
from rmvsnet.models.gru import CellWeights, GRURegularizer, GRUWeights

__all__ = ["ConcatCell", "FusedCell", "NativeGRUStep", "PlanarCell", "SplitCell", "cell_form", "channels_last_view",
           "native_cost", "native_usable"]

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
    """The ConvGRU regularizer of one sweep on buffers it owns (its state), plane by plane, in one of four
    forms per cell (a class each, :func:`cell_form` choosing; each reports its own buffer size, which
    :meth:`buffer_elements` and the memory model add up):

    * :class:`FusedCell` (input and state widths multiples of 16: the paper's first cell, 16 + 16): two Winograd F(4×4,
      3×3) convolutions (:func:`rmvsnet.native.winograd_conv3_`) that read x and h (then x and r ⊙ h) where
      they lie, their output transforms applying the gates (writing r ⊙ h and u) and the blend (the new
      state, in place): nothing is concatenated or copied;
    * :class:`ConcatCell` (x + K a multiple of 16, or those widths with ``fuse=False``): one [x, h] buffer
      that both convolutions read; fused kernels write r ⊙ h into it after the gates' conv and the new
      state after the candidate's;
    * :class:`SplitCell` (other widths, where oneDNN is slow): x and h convolved apart (x's gates and candidate in one
      conv), the kernels adding the parts;
    * :class:`PlanarCell` (the trailing cells of hidden width ≤ 4: the paper's 4 and 1), with the score conv:
      :func:`rmvsnet.native.planar_cell_`, vectors along the rows, where channels-last convolutions of 4 or 1
      channels waste most of each vector. Without planar cells the score conv runs once per chunk.

    The reduce conv (32 → 16) is Winograd too; ``winograd=False`` runs every conv on oneDNN.

    Args:
        reg: the model's :class:`GRURegularizer` (weights are read once, per sweep).
        height, width: the swept crop (feature pixels). dtype: float32 or float64.
        chunk: most planes per call. split: per cell, force the split (True) or concatenated (False) form.
        planar: run the narrow trailing cells on planar maps (None: where they qualify; False: never).
        winograd: run the 3×3 convs whose widths are multiples of 16 by Winograd F(4×4, 3×3) (None: yes;
            False: oneDNN's direct convs throughout).
        fuse: a cell whose widths are multiples of 16 (the first: 16 + 16) reads x and h where they are and
            applies its gates and blend in its Winograd convs' output transforms (None: yes; False: the
            [x, h] buffer and separate passes).

    Example:
        >>> reg = GRURegularizer().eval()
        >>> cost = torch.rand(2, 32, 6, 7)
        >>> step = NativeGRUStep(reg, 6, 7, torch.float32, chunk=2)
        >>> got = step(cost.contiguous(memory_format=torch.channels_last))
        >>> want, _ = reg.step_chunk(cost.transpose(0, 1)[None], reg.initial_state(cost[:1]))
        >>> bool(torch.allclose(got, want, atol=1e-5))
        True
    """

    def __init__(self, reg: GRURegularizer | GRUWeights, height: int, width: int, dtype: torch.dtype,
                 chunk: int = 4, split: list[bool] | None = None, planar: bool | None = None,
                 winograd: bool | None = None, fuse: bool | None = None):
        like = dict(dtype=dtype, device="cpu")
        reg = reg.conv_weights() if isinstance(reg, GRURegularizer) else reg

        def zeros(channels: int, batch: int = 1) -> torch.Tensor:
            return torch.zeros(batch, channels, height, width, **like).contiguous(memory_format=CL)

        def conv(weight, bias, padding, buffers: int = 1) -> _Conv:
            return _Conv(weight, bias, padding, zeros, like, winograd is not False, buffers)

        # two output buffers: the next plane's reduced cost is computed while this plane's is in use
        self.reduce = conv(-reg.reduce.weight, reg.reduce.bias, reg.reduce.padding, buffers=2)
        first_planar = len(reg.cells)
        if planar is not False and reg.score.is_plain_3x3:
            while first_planar > 0 and _planar_cell(reg.cells[first_planar - 1]):
                first_planar -= 1
        self.cells: list[_Cell] = []
        X = reg.reduce.weight.shape[0]
        for i, cell in enumerate(reg.cells[:first_planar]):
            form = cell_form(X, cell, None if split is None else split[i], winograd is not False, fuse is not False)
            self.cells.append(form(cell, X, zeros, conv, like))
            X = cell.hidden_channels
        if self.cells and isinstance(self.cells[0], FusedCell):
            self.x = zeros(self.cells[0].X)  # the reduced cost of the plane, read where it lies
        # planar cells: their input (the last channels-last map, transposed), then each cell's maps
        tail = reg.cells[first_planar:]
        maps = native.planar_maps(X + sum(PlanarCell.maps(cell.hidden_channels) for cell in tail), height, width,
                                  dtype)
        self.planar_input, o = maps[:X], X
        self.planar: list[PlanarCell] = []
        for cell in tail:
            n = PlanarCell.maps(cell.hidden_channels)
            self.planar.append(PlanarCell(cell, maps[o : o + n], like))
            o += n
            X = cell.hidden_channels
        if self.planar:
            self.history = None
            self.score = native.planar_weights(reg.score.weight.to(**like), reg.score.bias.to(**like))
        else:
            self.history = zeros(X, chunk)  # the last cell's states of a chunk, for one score conv
            self.score = _Conv(reg.score.weight, reg.score.bias, reg.score.padding, zeros, like, False)
        self.chunk, self.dtype = chunk, dtype

    def _plane(self, x: torch.Tensor, j: int, x_next: torch.Tensor | None, scores: torch.Tensor) -> None:
        """Plane j from its reduced cost x (1, X, h, w); ``x_next``, the next plane's, goes into the first
        cell's [x, h] buffer in the same pass as the first cell's blend (when that cell concatenates); the
        planar cells write the plane's scores into ``scores[j]`` (h, w)."""
        cells = self.cells
        for k, c in enumerate(cells):
            nxt = cells[k + 1] if k + 1 < len(cells) else None
            outs = [] if nxt is None or nxt.input_slot is None else [nxt.input_slot]
            if nxt is None and not self.planar:
                outs.append(self.history[j : j + 1])
            c.step(x if k == 0 else cells[k - 1].h, tuple(outs), x_next if k == 0 else None)
        if self.planar:
            native.to_planar_(self.planar_input, cells[-1].h if cells else x)
            xin = self.planar_input
            for c in self.planar:
                c.step(xin)
                xin = c.h
            native.planar_score(xin, self.score, scores[j])

    def __call__(self, cost: torch.Tensor) -> torch.Tensor:
        """c ≤ chunk planes: cost (c, C, h, w) channels-last → scores (1, c, h, w); the state advances."""
        c = cost.shape[0]
        if c > self.chunk:
            raise ValueError(f"at most {self.chunk} planes per call, got {c}")
        first = self.cells[0] if self.cells else None
        scores = torch.empty(c, *cost.shape[2:], dtype=self.dtype) if self.planar else None
        if isinstance(first, FusedCell):
            for j in range(c):
                self.reduce.into(cost[j : j + 1], self.x)
                self._plane(self.x, j, None, scores)
            return scores[None] if self.planar else self.score(self.history[:c])[:, 0][None]
        x = self.reduce(cost[:1])  # (1, X, h, w)
        if first is not None and first.input_slot is not None:
            native.copy_channels_(first.input_slot, x)
        for j in range(c):
            # the next plane's reduce conv does not depend on the state: run it now, so its copy into the
            # [x, h] buffer rides on this plane's blend
            x_next = self.reduce(cost[j + 1 : j + 2]) if j + 1 < c else None
            self._plane(x, j, x_next, scores)
            x = x_next
        if self.planar:
            return scores[None]
        return self.score(self.history[:c])[:, 0][None]

    @staticmethod
    def buffer_elements(input_channels: int, hidden_channels: tuple[int, ...], chunk: int, height: int,
                        width: int) -> int:
        """Elements of the maps a step holds at its peak, for a regularizer of 3×3 convolutions with these
        widths on an (height, width) crop (its own buffers and the conv outputs alive together; the
        memory model of :func:`rmvsnet.inference.memory.estimate_memory_bytes`)."""
        n = len(hidden_channels)
        first_planar = n
        while first_planar > 0 and hidden_channels[first_planar - 1] <= native.PLANAR_MAX_HIDDEN:
            first_planar -= 1
        forms, x = [], input_channels
        for k in hidden_channels[:first_planar]:
            forms.append(cell_form(x, k))
            x = k
        # the reduced cost: one map in place for a fused first cell, else this plane's and the next
        per_pixel = (1 if forms and forms[0] is FusedCell else 2) * input_channels
        x = input_channels
        for k, form in zip(hidden_channels[:first_planar], forms, strict=True):
            per_pixel += form.elements_per_pixel(x, k)
            x = k
        planar = 0
        if first_planar < n:
            rows = native.planar_maps_shape(1, height, width)
            planar = (x + sum(PlanarCell.maps(k) for k in hidden_channels[first_planar:])) * rows[1] * rows[2]
            per_pixel += chunk  # the scores of a chunk
        else:
            per_pixel += 2 * chunk * hidden_channels[-1]  # the last states of a chunk and their scores
        return per_pixel * height * width + planar

    @property
    def state(self) -> list[torch.Tensor]:
        """The hidden states (1, K, h, w): channels-last, then the planar cells' (the buffers themselves)."""
        return [cell.h for cell in self.cells] + [cell.h[None] for cell in self.planar]


def cell_form(x: int, cell: CellWeights | int, split: bool | None = None, winograd: bool = True,
              fuse: bool = True) -> type[_Cell]:
    """The form a channels-last ConvGRU cell with input width ``x`` runs in (one rule for the step and for
    its memory model): :class:`FusedCell` where both widths are multiples of the Winograd block (16) and
    both convs are plain 3×3, :class:`ConcatCell` where ``x + K`` is a multiple of 16, else
    :class:`SplitCell`; ``split`` forces split (True) or concatenated (False), ``winograd``/``fuse`` False
    rule the fused form out. ``cell`` may be a bare hidden width (K, 3×3 convs assumed).

    Example:
        >>> [cell_form(16, 16).__name__, cell_form(16, 4).__name__, cell_form(12, 4).__name__]
        ['FusedCell', 'SplitCell', 'ConcatCell']
    """
    k = cell if isinstance(cell, int) else cell.hidden_channels
    plain = True if isinstance(cell, int) else cell.gates.is_plain_3x3 and cell.candidate.is_plain_3x3
    sp = (x + k) % 16 != 0 if split is None else split
    wide = native.WINOGRAD_CHANNELS
    if not sp and winograd and fuse and (x + k) % wide == 0 and k % wide == 0 and plain:
        return FusedCell
    return SplitCell if sp else ConcatCell


class _Cell:
    """One channels-last ConvGRU cell of :class:`NativeGRUStep`, on buffers it owns; ``h`` its state
    (1, K, h, w). ``input_slot``: the map the previous cell (or the reduce conv) must write this cell's input
    into, or None when the cell reads its input where it lies."""

    input_slot: torch.Tensor | None = None

    def __init__(self, cell: CellWeights, X: int, zeros, conv, like: dict):
        self.K, self.X = cell.hidden_channels, X
        self.h = zeros(self.K)

    def step(self, x: torch.Tensor, outs: tuple[torch.Tensor, ...], x_next: torch.Tensor | None) -> None:
        """One plane: input x (1, X, h, w) → the new state in ``h``, copied into each of ``outs``; ``x_next``,
        the next plane's reduced cost, goes into this (first) cell's input slot in the same pass where the
        form can."""
        raise NotImplementedError

    @staticmethod
    def elements_per_pixel(x: int, k: int) -> int:
        """Elements per pixel of the maps this form holds at its peak (its buffers and conv outputs)."""
        raise NotImplementedError


class FusedCell(_Cell):
    """Both widths multiples of 16 (the paper's first cell, 16 + 16): two Winograd F(4×4, 3×3) convolutions
    (:func:`rmvsnet.native.winograd_gru_gates_`, :func:`~rmvsnet.native.winograd_gru_blend_`) that read x and
    h (then x and r ⊙ h) where they lie, their output transforms applying the gates (writing r ⊙ h and u) and
    the blend (the new state, in place): nothing is concatenated or copied."""

    def __init__(self, cell: CellWeights, X: int, zeros, conv, like: dict):
        super().__init__(cell, X, zeros, conv, like)
        g, c = cell.gates, cell.candidate
        self.gates = (native.winograd_weights(g.weight.to(**like)), g.bias.to(**like).contiguous())
        self.candidate = (native.winograd_weights(c.weight.to(**like)), c.bias.to(**like).contiguous())
        self.rh, self.u = zeros(self.K), zeros(self.K)

    def step(self, x, outs, x_next):
        native.winograd_gru_gates_(x, *self.gates, self.h, self.rh, self.u)
        native.winograd_gru_blend_(x, self.rh, *self.candidate, self.u, self.h, outs)

    @staticmethod
    def elements_per_pixel(x: int, k: int) -> int:
        return 3 * k  # state, r ⊙ h, u


class ConcatCell(_Cell):
    """``x + K`` a multiple of 16 (oneDNN's fast widths): one [x, h] buffer that both convolutions read; the
    kernels write r ⊙ h into it after the gates' conv and the new state after the candidate's (and, for the
    first cell, the next plane's reduced cost into its x slot)."""

    def __init__(self, cell: CellWeights, X: int, zeros, conv, like: dict):
        super().__init__(cell, X, zeros, conv, like)
        self.gates = conv(cell.gates.weight, cell.gates.bias, cell.gates.padding)
        self.candidate = conv(cell.candidate.weight, cell.candidate.bias, cell.candidate.padding)
        self.xh = zeros(X + self.K)
        self.input_slot = self.xh[:, :X]

    def step(self, x, outs, x_next):
        xh, K, X = self.xh, self.K, self.X
        g = self.gates(xh)
        native.gru_gates_(g, self.h, xh[:, X:], g[:, K:])
        cand = self.candidate(xh)
        copy = (xh[:, :X], x_next) if x_next is not None else None
        native.gru_blend_(cand, g[:, K:], self.h, (xh[:, X:], *outs), copy=copy)

    @staticmethod
    def elements_per_pixel(x: int, k: int) -> int:
        return k + (x + k) + 3 * k  # state, [x, h], conv outputs


class SplitCell(_Cell):
    """Other widths (where oneDNN is slow on the concatenation): x and h convolved apart (x's gates and
    candidate in one conv), the kernels adding the parts."""

    def __init__(self, cell: CellWeights, X: int, zeros, conv, like: dict):
        super().__init__(cell, X, zeros, conv, like)
        g, c = cell.gates, cell.candidate
        self.x_conv = conv(torch.cat([g.weight[:, :X], c.weight[:, :X]]), torch.cat([g.bias, c.bias]), g.padding)
        self.gh_conv = conv(g.weight[:, X:], None, g.padding)  # no bias on the h parts
        self.ch_conv = conv(c.weight[:, X:], None, c.padding)
        self.rh = zeros(self.K)

    def step(self, x, outs, x_next):
        K = self.K
        xg = self.x_conv(x)  # (1, 3K): x's [r, u, candidate]
        gh = self.gh_conv(self.h)  # (1, 2K)
        native.gru_gates_(xg[:, : 2 * K], self.h, self.rh, gh[:, K:], g2=gh)
        ch = self.ch_conv(self.rh)
        native.gru_blend_(xg[:, 2 * K :], gh[:, K:], self.h, outs, c2=ch)

    @staticmethod
    def elements_per_pixel(x: int, k: int) -> int:
        return k + k + 6 * k  # state, r ⊙ h, conv outputs


class PlanarCell:
    """A trailing narrow cell (hidden width ≤ :data:`rmvsnet.native.PLANAR_MAX_HIDDEN`: the paper's 4 and 1) on
    planar maps (:func:`rmvsnet.native.planar_cell_`): vectors along the rows, where channels-last convolutions
    of 4 or 1 channels waste most of each vector. Its maps (state h, r ⊙ h, u: :meth:`maps` planes) are a
    slice of the step's one :func:`rmvsnet.native.planar_maps` block."""

    def __init__(self, cell: CellWeights, maps: torch.Tensor, like: dict):
        K = self.K = cell.hidden_channels
        if maps.shape[0] != self.maps(K):
            raise ValueError(f"a planar cell of width {K} takes {self.maps(K)} planar maps, got {maps.shape[0]}")
        self.h, self.rh, self.u = maps[:K], maps[K : 2 * K], maps[2 * K :]
        self.gates = native.planar_weights(cell.gates.weight.to(**like), cell.gates.bias.to(**like))
        self.candidate = native.planar_weights(cell.candidate.weight.to(**like), cell.candidate.bias.to(**like))

    def step(self, x: torch.Tensor) -> None:
        """One plane: input x (X, h, w) planar maps → the new state in ``h``."""
        native.planar_cell_(x, self.h, self.rh, self.u, self.gates, self.candidate)

    @staticmethod
    def maps(k: int) -> int:
        """Planar maps (padded planes of the crop) this form holds for hidden width k: state, r ⊙ h, u."""
        return 3 * k


class _Conv:
    """One convolution of the step, channels-last in and out: Winograd F(4×4, 3×3)
    (:func:`rmvsnet.native.winograd_conv3_`, 4× fewer multiplies than a direct conv) into buffers it owns
    (``buffers`` of them, used in turn) where it qualifies (3×3, padding 1, channel counts multiples of 16),
    else oneDNN's direct conv (``F.conv2d``, a fresh output)."""

    def __init__(self, weight: torch.Tensor, bias: torch.Tensor | None, padding, zeros, like: dict,
                 winograd: bool, buffers: int = 1):
        weight = weight.detach().to(**like)
        self.bias = None if bias is None else bias.detach().to(**like).contiguous()
        self.padding = padding
        cout, cin = weight.shape[:2]
        self.winograd = (winograd and tuple(weight.shape[2:]) == (3, 3) and tuple(padding) == (1, 1)
                         and cin % native.WINOGRAD_CHANNELS == 0 and cout % native.WINOGRAD_CHANNELS == 0)
        if self.winograd:
            self.U = native.winograd_weights(weight)
            self.outs, self.turn = None, 0  # allocated on the first call (``into`` needs none)
            self._new_outs = lambda: [zeros(cout) for _ in range(buffers)]
        else:
            self.weight = weight.contiguous(memory_format=CL)

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        """x (B, Cin, h, w) channels-last (B = 1 for Winograd) → (B, Cout, h, w) channels-last."""
        if not self.winograd:
            y = F.conv2d(x, self.weight, self.bias, padding=self.padding)
            return y if y.is_contiguous(memory_format=CL) else y.contiguous(memory_format=CL)
        if self.outs is None:
            self.outs = self._new_outs()
        out = self.outs[self.turn]
        self.turn = (self.turn + 1) % len(self.outs)
        native.winograd_conv3_(x, self.U, self.bias, out)
        return out

    def into(self, x: torch.Tensor, out: torch.Tensor) -> None:
        """The conv of x (1, Cin, h, w) written into out (1, Cout, h, w), a channels-last map or channel slice."""
        if self.winograd:
            native.winograd_conv3_(x, self.U, self.bias, out)
        else:
            native.copy_channels_(out, self(x))


def _planar_cell(cell: CellWeights) -> bool:
    """Whether a ConvGRU cell runs on the planar kernels (narrow, 3×3 convolutions)."""
    return cell.hidden_channels <= native.PLANAR_MAX_HIDDEN and cell.gates.is_plain_3x3 \
        and cell.candidate.is_plain_3x3
