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
    # the depth is the winning plane's: where the winners agree, the depths do to rounding
    ddepth = (got["depth"] - want["depth"])[same].abs().max().item() if same.any() else 0.0
    scale = want["depth"].abs().max().item()
    assert ddepth <= 1e-6 * scale, (label, ddepth)


def assert_close(got: torch.Tensor, want: torch.Tensor, atol: float, label: str = "") -> None:
    """|got − want| ≤ atol everywhere, printing the largest difference."""
    err = (got.double() - want.double()).abs().max().item()
    print(f"{label}: largest difference {err:.3e} (tolerance {atol:.1e})")
    assert err <= atol, (label, err)
