import pytest
import torch

from rmvsnet.errors import InputError
from rmvsnet.geometry import depth_hypotheses, nearest_hypothesis_index, num_depth_from_resolution


def test_inverse_sampling_matches_the_paper_formula_by_hand():
    dmin, dmax, D = 425.0, 935.0, 5
    got = depth_hypotheses(dmin, dmax, D)[0]
    # d(i) = ((1/dmin - 1/dmax) * i/(D-1) + 1/dmax)^-1, then ascending
    want = sorted(1.0 / ((1 / dmin - 1 / dmax) * i / (D - 1) + 1 / dmax) for i in range(D))
    assert torch.allclose(got, torch.tensor(want, dtype=torch.float64), rtol=1e-12)
    assert got[0].item() == pytest.approx(425.0) and got[-1].item() == pytest.approx(935.0)
    # equal spacing in 1/d
    step = torch.full((D - 1,), (1 / dmax - 1 / dmin) / (D - 1), dtype=torch.float64)
    assert torch.allclose(torch.diff(1 / got), step)


def test_uniform_sampling_and_batching():
    h = depth_hypotheses(torch.tensor([1.0, 2.0]), torch.tensor([3.0, 6.0]), 3, inverse=False)
    assert h.tolist() == [[1.0, 2.0, 3.0], [2.0, 4.0, 6.0]]


@pytest.mark.parametrize("inverse", [False, True])
def test_nearest_index_recovers_each_hypothesis(inverse):
    hyp = depth_hypotheses(2.0, 10.0, 33, inverse=inverse)  # (1, 33)
    depth = hyp.reshape(1, 3, 11).clone()
    idx, ok = nearest_hypothesis_index(depth, 2.0, 10.0, 33, inverse=inverse)
    assert ok.all() and idx.flatten().tolist() == list(range(33))
    # brute force nearest in the sampling's own spacing for random depths
    d = torch.rand(1, 5, 7, dtype=torch.float64) * 8 + 2
    idx, _ = nearest_hypothesis_index(d, 2.0, 10.0, 33, inverse=inverse)
    f = (lambda x: 1 / x) if inverse else (lambda x: x)
    dist = (f(d)[..., None] - f(hyp[0])).abs()  # (1, 5, 7, 33)
    brute = dist.argmin(-1)
    # the same index, or a tie: both candidates equally near within float64 rounding
    gap = (dist.gather(-1, idx[..., None]) - dist.gather(-1, brute[..., None])).abs().max().item()
    print(f"index mismatches {(idx != brute).sum().item()}, largest distance gap {gap:.1e}")
    assert gap < 1e-12


def test_nearest_index_masks_out_of_range_and_missing():
    d = torch.tensor([[[0.0, 1.0, 5.0, 12.0, float("nan")]]], dtype=torch.float64)  # 12: beyond half a spacing
    _, ok = nearest_hypothesis_index(d, 2.0, 10.0, 16)
    assert ok.tolist() == [[[False, False, True, False, False]]]


def test_num_depth_formula_by_hand():
    K = torch.tensor([[[200.0, 0, 100], [0, 200.0, 80], [0, 0, 1]]], dtype=torch.float64)
    E = torch.eye(4, dtype=torch.float64)[None]
    dmin, dmax = 2.0, 8.0
    rho = dmin / 200.0  # neighbouring pixels at depth dmin are dmin/f apart
    want = round((1 / dmin - 1 / dmax) / (1 / dmin - 1 / (dmin + rho)))
    got = num_depth_from_resolution(K, E, torch.tensor([dmin], dtype=torch.float64),
                                    torch.tensor([dmax], dtype=torch.float64))
    assert got.item() == want == 151


def test_bad_ranges_raise():
    with pytest.raises(InputError, match="d_min < d_max"):
        depth_hypotheses(5.0, 5.0, 8)
    with pytest.raises(InputError, match="at least 2"):
        depth_hypotheses(1.0, 5.0, 1)
