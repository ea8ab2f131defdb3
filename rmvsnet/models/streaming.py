"""Streaming winner-take-all over depth with an exact online softmax probability.

While scores arrive plane by plane (or chunk by chunk) we keep, per pixel, only the best score, its
plane index and an online log-sum-exp: a running maximum ``m`` and a sum ``s`` of ``exp(x − m)``
rescaled whenever ``m`` grows, ``s ← s·exp(m_old − m_new) + Σ exp(x − m_new)``. The winner's softmax
probability over all D planes is then ``exp(best − (m + log s))``: exact, and it never overflows
(the reference implementation summed raw exponentials).

Convention: ties resolve to the lowest plane index whatever the sweep order, which matches
``torch.argmax`` over a volume stored in ascending depth order.

Sub-plane depth: with ``window`` K > 0 the accumulator also keeps, per pixel, the scores of the winner's
planes i − K … i + K (and the last K planes fed, the winner's possible earlier neighbours): O(K·h·w) memory,
still independent of D. :meth:`StreamingWinnerTakeAll.mean_index` is then the softmax-weighted mean plane
index over that window, exactly as over the full volume when the planes arrive in a monotone order (either
direction, any chunking: every sweep of the engine); planes of the window that arrived earlier than the last
K are left out. At D = 192 inverse planes the spacing near d_max is d_max / (d_min·191) of the range (2.6 %
for d_max / d_min = 5), coarser than a 1 %-of-range error: the mean index places the depth between planes.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Iterator

import torch

from rmvsnet.geometry import depth_at_index

__all__ = ["DEFAULT_SUBPLANE", "accumulate_both_directions", "lagged_plane_scores", "logsumexp_update",
           "StreamingWinnerTakeAll"]

#: planes each side of the winner that ``rmvsnet depth`` averages for its sub-plane depth (``--subplane``). On the
#: tuning scenes (seeds 40010-40014, 640x512, D = 192) the winner ± 3 planes scored 0.008 more pixels within 1 % of
#: the range than the winner's plane for the GRU, 0.004 for the ZNCC sweep (``benchmarks/subplane.py``).
DEFAULT_SUBPLANE = 3


def logsumexp_update(
    m: torch.Tensor | None, s: torch.Tensor | None, x: torch.Tensor, dim: int = 1
) -> tuple[torch.Tensor, torch.Tensor]:
    """Fold new values into a running log-sum-exp ``m + log(s)``.

    Args:
        m, s: running maximum and rescaled sum (shape of ``x`` without ``dim``), or None to start.
        x: new finite values; ``dim`` is reduced.

    Returns:
        the updated (m, s).

    Example:
        >>> x = torch.tensor([[1e4, -1e4, 3.0, 1e4 - 1.0]])
        >>> m, s = logsumexp_update(None, None, x[:, :2])
        >>> m, s = logsumexp_update(m, s, x[:, 2:])
        >>> bool(torch.isclose(m + s.log(), torch.logsumexp(x, 1)).all())
        True
    """
    m_chunk = x.amax(dim=dim)
    m_new = m_chunk if m is None else torch.maximum(m, m_chunk)
    s_chunk = torch.exp(x - m_new.unsqueeze(dim)).sum(dim=dim)
    s_new = s_chunk if s is None else s * torch.exp(m - m_new) + s_chunk
    return m_new, s_new


class StreamingWinnerTakeAll:
    """Accumulates per-pixel scores over depth planes with O(h·w) memory.

    Args:
        window: K, the planes each side of the winner kept for :meth:`mean_index` (0: none).

    Example:
        >>> acc = StreamingWinnerTakeAll()
        >>> x = torch.randn(2, 6, 3, 4)
        >>> acc.update(x[:, 3:], torch.arange(3, 6)); acc.update(x[:, :3], torch.arange(3))
        >>> best, index, lse = acc.result()
        >>> bool((index == x.argmax(1)).all()), bool(torch.allclose(lse, torch.logsumexp(x, 1)))
        (True, True)
        >>> acc = StreamingWinnerTakeAll(window=1)
        >>> x = torch.tensor([1e-4, 1.0, 3.0, 3.0, 1e-4], dtype=torch.float64).log().reshape(1, 5, 1, 1)
        >>> for i in range(0, 5, 2):
        ...     acc.update(x[:, i : i + 2], torch.arange(i, min(i + 2, 5)))
        >>> round(float(acc.mean_index()), 6)  # winner 2 (the lower of a tie); planes 1, 2, 3 weigh 1 : 3 : 3
        2.285714
    """

    def __init__(self, window: int = 0) -> None:
        if window < 0:
            raise ValueError(f"window must be >= 0, got {window}")
        self.window = window
        self.best: torch.Tensor | None = None
        self.index: torch.Tensor | None = None
        self.m: torch.Tensor | None = None
        self.s: torch.Tensor | None = None
        self.near: torch.Tensor | None = None  # (B, 2K + 1, h, w) scores of planes index − K … index + K
        self.recent: tuple[torch.Tensor, torch.Tensor] | None = None  # the last K planes fed: (indices, scores)

    def update(self, scores: torch.Tensor, indices: torch.Tensor) -> None:
        """Add scores (B, c, h, w) of the planes ``indices`` (c,) (any order, each plane once; c may be 0)."""
        if scores.shape[1] != indices.shape[0]:
            raise ValueError(f"{scores.shape[1]} planes of scores for {indices.shape[0]} plane indices")
        if indices.shape[0] == 0:  # a step of a regularizer that lags may score no plane
            return
        indices = indices.to(scores.device)
        fed = (indices, scores)  # in the order fed, for the window
        order = torch.argsort(indices)  # ascending, so ``max`` returns the lowest index among ties
        scores, indices = scores[:, order], indices[order]
        best, arg = scores.max(dim=1)
        index = indices[arg]
        if self.best is None:
            self.best, self.index = best, index
            better = torch.ones_like(best, dtype=torch.bool)
        else:
            better = (best > self.best) | ((best == self.best) & (index < self.index))
            self.best = torch.where(better, best, self.best)
            self.index = torch.where(better, index, self.index)
        self.m, self.s = logsumexp_update(self.m, self.s, scores, dim=1)
        if self.window:
            self._update_window(better, *fed)

    def _update_window(self, moved: torch.Tensor, indices: torch.Tensor, scores: torch.Tensor) -> None:
        """Refill the window of pixels whose winner ``moved`` (B, h, w) from the last K planes fed and this chunk,
        and add this chunk's planes that fall in every pixel's window."""
        k = self.window
        if self.recent is not None:
            indices, scores = torch.cat([self.recent[0], indices]), torch.cat([self.recent[1], scores], 1)
        if self.near is None:
            self.near = scores.new_full((scores.shape[0], 2 * k + 1, *scores.shape[2:]), -torch.inf)
        self.near = torch.where(moved[:, None], -torch.inf, self.near)
        for p in range(indices.shape[0]):  # K + c planes: the same score twice is written twice
            slot = indices[p] - self.index + k  # (B, h, w)
            inside = (slot >= 0) & (slot <= 2 * k)
            slot = slot.clamp(0, 2 * k)[:, None]
            self.near.scatter_(1, slot, torch.where(inside, scores[:, p], self.near.gather(1, slot)[:, 0])[:, None])
        self.recent = (indices[-k:], scores[:, -k:])

    def mean_index(self) -> torch.Tensor:
        """Softmax-weighted mean plane index (B, h, w) over the winner ± ``window`` planes (float; the winner's
        index when ``window`` is 0)."""
        if self.best is None:
            raise RuntimeError("no scores were accumulated")
        if not self.window:
            return self.index.to(self.best.dtype)
        offsets = torch.arange(-self.window, self.window + 1, device=self.best.device, dtype=self.best.dtype)
        w = torch.exp(self.near - self.best[:, None])  # the winner weighs 1; planes not seen weigh 0
        return self.index + (w * offsets[:, None, None]).sum(1) / w.sum(1)

    def depth(self, depths: torch.Tensor) -> torch.Tensor:
        """Each pixel's depth (B, h, w) over ``depths`` (B, D) ascending: the winning plane's (exactly, for
        ``window`` 0), else at :meth:`mean_index` in the planes' own spacing
        (:func:`~rmvsnet.geometry.depth_at_index`)."""
        if self.index is None:
            raise RuntimeError("no scores were accumulated")
        if not self.window:
            return depths.gather(1, self.index.reshape(self.index.shape[0], -1)).reshape(self.index.shape)
        return depth_at_index(depths, self.mean_index())

    def result(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(best score, best index (long), log-sum-exp), each (B, h, w)."""
        if self.best is None:
            raise RuntimeError("no scores were accumulated")
        return self.best, self.index, self.m + torch.log(self.s)


def lagged_plane_scores(
    order: torch.Tensor,
    chunk: int,
    score_chunk: Callable[[torch.Tensor], torch.Tensor],
    finish: Callable[[], torch.Tensor | None],
) -> Iterator[tuple[torch.Tensor, torch.Tensor]]:
    """One sweep over ``order`` (P,), ``chunk`` planes at a time: yields (plane indices (k,), scores (B, k, h, w)).

    ``score_chunk(planes)`` feeds the planes (c,) to a regularizer and returns the scores of the next k planes
    not yet scored, in sweep order: k = c, or fewer for a regularizer that lags (the sliding-window U-Net);
    ``finish()`` returns the scores of the planes still held after the last chunk, or None.

    Example:
        >>> held = []
        >>> def score(planes):  # scores each plane one chunk late: a lagging regularizer
        ...     out = torch.cat(held, 1) if held else torch.zeros(1, 0, 1, 1)
        ...     held[:] = [planes.double().reshape(1, -1, 1, 1)]
        ...     return out
        >>> got = list(lagged_plane_scores(torch.arange(5), 2, score, lambda: held[0]))
        >>> [(i.tolist(), s.flatten().tolist()) for i, s in got]
        [([], []), ([0, 1], [0.0, 1.0]), ([2, 3], [2.0, 3.0]), ([4], [4.0])]
    """
    scored = 0
    for s in range(0, order.shape[0], chunk):
        scores = score_chunk(order[s : s + chunk])
        yield order[scored : scored + scores.shape[1]], scores
        scored += scores.shape[1]
    rest = finish()
    if rest is not None:
        yield order[scored : scored + rest.shape[1]], rest


def accumulate_both_directions(
    sweep: Callable[[torch.Tensor], Iterable[tuple[torch.Tensor, torch.Tensor]]],
    num_planes: int,
    acc: StreamingWinnerTakeAll,
    device: torch.device | str = "cpu",
) -> None:
    """Feed ``acc`` each plane's mean score over a forward and a backward sweep (the ``"both"`` direction).

    The forward sweep's scores are kept (B, P, h, w), so memory grows with the number of planes P;
    the backward sweep then adds each plane's mean of its two scores.

    Args:
        sweep: ``sweep(order)`` runs one sweep over the plane indices ``order`` (P,) and yields
            (indices (c,), scores (B, c, h, w)) chunk by chunk, in that order.
        num_planes: P; the planes are 0 … P − 1 (forward) and P − 1 … 0 (backward).
        acc: the winner-take-all to feed. device: where the plane indices live.

    Example:
        >>> fwd, bwd = torch.tensor([0.0, 2.0, 1.0]), torch.tensor([0.0, 0.0, 3.0])
        >>> table = {True: fwd, False: bwd}
        >>> def sweep(order):
        ...     scores = table[bool(order[0] == 0)]  # a fake recurrent net: other scores each way
        ...     for i in order:
        ...         yield i[None], scores[i].reshape(1, 1, 1, 1)
        >>> acc = StreamingWinnerTakeAll()
        >>> accumulate_both_directions(sweep, 3, acc)
        >>> best, index, _ = acc.result()
        >>> float(best), int(index)  # means 0, 1, 2
        (2.0, 2)
    """
    order = torch.arange(num_planes, device=device)
    kept = None
    for idx, scores in sweep(order):
        if kept is None:
            kept = scores.new_empty(scores.shape[0], num_planes, *scores.shape[2:])
        kept[:, idx] = scores
    for idx, scores in sweep(order.flip(0)):
        acc.update(0.5 * (scores + kept[:, idx]), idx)
