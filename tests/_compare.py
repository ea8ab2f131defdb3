"""Comparisons of results from different code paths (tolerances, never exact equality), and the
brute-force references they compare against."""

import math

import numpy as np


def bilinear_at(img: np.ndarray, u: float, v: float) -> np.ndarray:
    """Bilinear sample of ``img`` (C, H, W) at one point (u, v) in pixels, zero outside: numpy float64, the
    per-pixel reference for the warps."""
    C, H, W = img.shape
    x0, y0 = math.floor(u), math.floor(v)
    out = np.zeros(C)
    for dy in (0, 1):
        for dx in (0, 1):
            x, y = x0 + dx, y0 + dy
            if 0 <= x < W and 0 <= y < H:
                out += (1 - abs(u - x)) * (1 - abs(v - y)) * img[:, y, x]
    return out


def assert_same_winner(index, want, scores, atol, label=""):
    """Winner-take-all indices of two code paths agree, or differ only at near-ties.

    ``index``/``want`` (B, h, w) int64 from the two paths; ``scores`` (B, D, h, w) the reference path's
    scores. Where the indices differ, the reference scores of the two picks must lie within ``atol``
    (rounding can swap a near-tie between paths; anything else is a real disagreement). Prints the count
    and the largest gap.
    """
    differ = index != want
    picked = scores.gather(1, index[:, None])[:, 0]
    best = scores.gather(1, want[:, None])[:, 0]
    gap = (best - picked).abs()[differ].max().item() if differ.any() else 0.0
    print(f"{label} winners differ at {int(differ.sum())} of {differ.numel()} pixels, largest score gap {gap:.2e}")
    assert gap <= atol, (label, gap)
