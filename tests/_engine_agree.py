"""Agreement of two depth-engine results (different code paths): winners and probabilities within stated
tolerances, never exact equality. Each check prints its largest difference."""

from __future__ import annotations

import torch


def assert_winners_agree(got: dict, want: dict, prob_atol: float, min_same: float = 0.995, label: str = "") -> None:
    """``got`` and ``want`` (dicts of ``index`` (B, h, w) int64, ``prob`` and ``depth`` (B, h, w))
    agree: at least ``min_same`` of the pixels pick the same plane, the others a neighbouring plane (a
    near-tie that rounding can swap), and the probabilities of the pixels that agree within ``prob_atol``."""
    same = got["index"] == want["index"]
    frac = same.double().mean().item()
    planes = (got["index"] - want["index"]).abs().max().item()
    dprob = (got["prob"] - want["prob"])[same].abs().max().item() if same.any() else 0.0
    print(f"{label}: same plane at {frac:.5f} of {same.numel()} pixels, largest plane difference {planes}, "
          f"largest |Δprob| where the same {dprob:.2e}")
    assert frac >= min_same, (label, frac)
    assert planes <= 1, (label, planes)
    assert dprob <= prob_atol, (label, dprob)
    # where the winners agree, so do the depths (the winning plane's, or the same window's mean) to rounding
    ddepth = (got["depth"] - want["depth"])[same].abs().max().item() if same.any() else 0.0
    scale = want["depth"].abs().max().item()
    assert ddepth <= 1e-6 * scale, (label, ddepth)


def assert_close(got: torch.Tensor, want: torch.Tensor, atol: float, label: str = "") -> None:
    """|got − want| ≤ atol everywhere, printing the largest difference."""
    err = (got.double() - want.double()).abs().max().item()
    print(f"{label}: largest difference {err:.3e} (tolerance {atol:.1e})")
    assert err <= atol, (label, err)


def assert_near_ties(index: torch.Tensor, logits: torch.Tensor, atol: float, label: str = "") -> None:
    """Where a lower-precision path picks another plane than the float64 reference's argmax, it picked a
    near-tie: the reference logits (B, D, h, w) of the two planes lie within ``atol``. Prints the count and
    the largest gap."""
    best, want = logits.max(1)
    picked = logits.gather(1, index[:, None])[:, 0]
    gap = (best - picked).max().item()
    print(f"{label}: {int((index != want).sum())} of {index.numel()} pixels pick another plane than float64, "
          f"largest logit gap {gap:.2e} (tolerance {atol:.0e})")
    assert gap <= atol, (label, gap)
