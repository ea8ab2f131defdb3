"""Comparisons of results from different code paths (tolerances, never exact equality)."""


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
