"""Online log-sum-exp and streaming winner-take-all against torch.logsumexp / argmax."""

from __future__ import annotations

import pytest
import torch

from rmvsnet.models import StreamingWinnerTakeAll, logsumexp_update


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("chunk", [1, 4, 7])
def test_online_lse_extreme_values(dtype, chunk):
    g = torch.Generator().manual_seed(0)
    x = (torch.randn(2, 29, 3, 5, generator=g, dtype=torch.float64) * 1e4).to(dtype)
    x[0, 5] = 3e4  # far above everything else
    x[1, :, 0, 0] = -2e4  # a pixel whose scores are all very negative
    m = s = None
    for i in range(0, x.shape[1], chunk):
        m, s = logsumexp_update(m, s, x[:, i : i + chunk], dim=1)
    got = m + torch.log(s)
    want = torch.logsumexp(x.double(), dim=1)
    assert bool(torch.isfinite(got).all())
    # float32 rounding of a 1e4-scale value is ~1e-3 in absolute terms
    tol = 1e-9 if dtype == torch.float64 else 4e-3 * 1e4 * 1e-4
    assert torch.allclose(got.double(), want, atol=tol, rtol=0)
    # the naive sum of raw exponentials overflows here: the online form is what keeps it finite
    assert not bool(torch.isfinite(torch.exp(x.double()).sum(1).log()).all())


def test_streaming_wta_probability_and_order_independence():
    g = torch.Generator().manual_seed(1)
    x = torch.randn(1, 10, 4, 4, generator=g, dtype=torch.float64) * 50
    want_p, want_i = torch.softmax(x, 1).max(1)
    for perm in (torch.arange(10), torch.arange(10).flip(0), torch.randperm(10, generator=g)):
        acc = StreamingWinnerTakeAll()
        for i in range(0, 10, 3):
            idx = perm[i : i + 3]
            acc.update(x[:, idx], idx)
        best, index, lse = acc.result()
        assert torch.equal(index, want_i)
        assert torch.allclose(torch.exp(best - lse), want_p, atol=1e-12)


def test_ties_resolve_to_lowest_index_in_any_sweep_order():
    x = torch.zeros(1, 6, 1, 1)
    x[0, [1, 4]] = 2.0
    for order in (torch.arange(6), torch.arange(6).flip(0)):
        acc = StreamingWinnerTakeAll()
        for i in order:
            acc.update(x[:, i : i + 1], i[None])
        assert int(acc.result()[1]) == int(x.argmax(1)) == 1
