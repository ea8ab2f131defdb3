"""ConvGRUCell and the GRU regularizer against hand-written per-pixel float64 computations."""

from __future__ import annotations

import numpy as np
import torch

from rmvsnet.models import ConvGRUCell, GRURegularizer


def _conv_at(weight: np.ndarray, bias: np.ndarray, x: np.ndarray, i: int, j: int) -> np.ndarray:
    """One output pixel of a 'same' zero-padded 2D convolution (cross-correlation), by loops."""
    out_c, in_c, k, _ = weight.shape
    r = k // 2
    H, W = x.shape[1:]
    acc = bias.copy()
    for o in range(out_c):
        for c in range(in_c):
            for di in range(k):
                for dj in range(k):
                    y, xx = i + di - r, j + dj - r
                    if 0 <= y < H and 0 <= xx < W:
                        acc[o] += weight[o, c, di, dj] * x[c, y, xx]
    return acc


def _sigmoid(z: np.ndarray) -> np.ndarray:
    return 1 / (1 + np.exp(-z))


def test_convgru_cell_equations_per_pixel():
    torch.manual_seed(0)
    cell = ConvGRUCell(2, 3).double()
    x = torch.randn(1, 2, 5, 6, dtype=torch.float64)
    h = torch.randn(1, 3, 5, 6, dtype=torch.float64)
    got = cell(x, h)[0].detach().numpy()
    wg, bg = cell.gates.weight.detach().numpy(), cell.gates.bias.detach().numpy()
    wc, bc = cell.candidate.weight.detach().numpy(), cell.candidate.bias.detach().numpy()
    xn, hn = x[0].numpy(), h[0].numpy()
    xh = np.concatenate([xn, hn])
    H, W = xn.shape[1:]
    # gates first, at every pixel (the candidate's convolution needs r·h in a neighbourhood)
    r = np.zeros_like(hn)
    u = np.zeros_like(hn)
    for i in range(H):
        for j in range(W):
            g = _sigmoid(_conv_at(wg, bg, xh, i, j))
            r[:, i, j], u[:, i, j] = g[:3], g[3:]
    xrh = np.concatenate([xn, r * hn])
    want = np.zeros_like(hn)
    for i in range(H):
        for j in range(W):
            c = np.tanh(_conv_at(wc, bc, xrh, i, j))
            want[:, i, j] = u[:, i, j] * hn[:, i, j] + (1 - u[:, i, j]) * c
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-12)


def test_initial_state_is_zero_and_state_carries():
    torch.manual_seed(0)
    reg = GRURegularizer(in_channels=4, input_channels=3, hidden_channels=(3, 2, 1)).double()
    cost = torch.rand(2, 4, 3, 6, 7, dtype=torch.float64)  # (B, C, D, h, w)
    state = reg.initial_state(cost[:, :, 0])
    assert [tuple(s.shape) for s in state] == [(2, 3, 6, 7), (2, 2, 6, 7), (2, 1, 6, 7)]
    assert all(bool((s == 0).all()) for s in state)
    # a manual sweep with the equations composed by hand equals the module's forward
    hs = [torch.zeros_like(s) for s in state]
    want = []
    for d in range(3):
        x = reg.reduce(-cost[:, :, d])
        for k, cell in enumerate(reg.cells):
            r, u = torch.sigmoid(cell.gates(torch.cat([x, hs[k]], 1))).chunk(2, 1)
            c = torch.tanh(cell.candidate(torch.cat([x, r * hs[k]], 1)))
            hs[k] = u * hs[k] + (1 - u) * c
            x = hs[k]
        want.append(reg.score(x)[:, 0])
    got = reg(cost)
    assert torch.allclose(got, torch.stack(want, 1), atol=1e-12)
    # the output at a plane depends on the earlier planes (recurrence), not only on its own cost
    changed = cost.clone()
    changed[:, :, 0] += 1.0
    got2 = reg(changed)
    assert not torch.allclose(got[:, 2], got2[:, 2])
