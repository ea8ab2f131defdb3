import numpy as np
import torch

from rmvsnet.geometry import image_gradients, zncc


def test_zncc_matches_bruteforce_inside_the_image():
    g = torch.Generator().manual_seed(0)
    a = torch.rand(1, 3, 12, 14, generator=g, dtype=torch.float64)
    b = 0.5 * a + 0.3 * torch.rand(1, 3, 12, 14, generator=g, dtype=torch.float64)
    z = zncc(a, b, window=5, eps=0.0)[0].numpy()
    A, B = a[0].numpy(), b[0].numpy()
    for y in range(2, 10):
        for x in range(2, 12):
            pa = A[:, y - 2 : y + 3, x - 2 : x + 3]
            pb = B[:, y - 2 : y + 3, x - 2 : x + 3]
            da = pa - pa.mean(axis=(1, 2), keepdims=True)
            db = pb - pb.mean(axis=(1, 2), keepdims=True)
            want = (da * db).sum() / np.sqrt((da**2).sum() * (db**2).sum())
            assert abs(z[y, x] - want) < 1e-9


def test_zncc_is_invariant_to_gain_and_offset_and_detects_anticorrelation():
    a = torch.rand(1, 1, 20, 20, dtype=torch.float64)
    assert (zncc(a, 3 * a + 2)[0, 3:-3, 3:-3] > 0.9999).all()
    assert (zncc(a, -a)[0, 3:-3, 3:-3] < -0.9999).all()


def test_image_gradients_of_a_plane():
    yy, xx = torch.meshgrid(torch.arange(8.0), torch.arange(9.0), indexing="ij")
    g = image_gradients((2 * xx - 3 * yy)[None, None])
    assert torch.allclose(g[0, 0, 0, 1:-1, 1:-1], torch.full((6, 7), 2.0))
    assert torch.allclose(g[0, 0, 1, 1:-1, 1:-1], torch.full((6, 7), -3.0))
