"""The planar ConvGRU kernels and the Winograd F(4x4, 3x3) convolutions of ``rmvsnet.native`` against torch:
``to_planar_`` (exact copies, the padding left zero), ``planar_cell_`` against ``ConvGRUCell``,
``planar_score`` against ``Conv2d``, ``winograd_conv3_`` (one or two input maps, ReLU) against ``F.conv2d``,
``winograd_gru_gates_`` / ``winograd_gru_blend_`` against ``ConvGRUCell`` (float64: to 1e-12; float32:
against the float64 reference), and ``NativeGRUStep``'s planar / Winograd / fused options against
``GRURegularizer.step_chunk``."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F

from rmvsnet import native
from rmvsnet.inference.native_step import ConcatCell, FusedCell, NativeGRUStep, SplitCell, cell_form
from rmvsnet.models import GRURegularizer
from rmvsnet.models.gru import ConvGRUCell

pytestmark = pytest.mark.skipif(not native.available(), reason=f"native kernels: {native.disabled_reason()}")

CL = torch.channels_last
LEFT = 16  # zero columns before x = 0 in a planar map's rows (native._PLANAR_LEFT)


def planar_padding(view: torch.Tensor) -> torch.Tensor:
    """Everything of a planar_maps() view's base outside the view (its planes' pads), as a copy."""
    base = view._base
    n, h, w = view.shape
    pad = base.clone()
    pad[:, 1 : h + 1, LEFT : LEFT + w] = 0
    return pad


def channels_last(t: torch.Tensor) -> torch.Tensor:
    """t (1, C, h, w) as an NHWC-strided view (strides (hwC, 1, wC, C) even where h = w = 1, unlike
    ``contiguous(memory_format=channels_last)``, which leaves a 1x1 map's NCHW strides as they are)."""
    n, c, h, w = t.shape
    return torch.empty(n, h, w, c, dtype=t.dtype).copy_(t.permute(0, 2, 3, 1)).permute(0, 3, 1, 2)


# ------------------------------------------------------------------------------------------------ planar maps
def test_planar_maps_geometry():
    """planar_maps: an (n, h, w) zero view of an (n, h + 2, ceil64(w) + 32) zero tensor, one row and 16 columns in."""
    for h, w, rs in ((3, 5, 96), (7, 64, 96), (2, 65, 160), (1, 129, 224)):
        for dtype in (torch.float32, torch.float64):
            m = native.planar_maps(3, h, w, dtype)
            assert m.shape == (3, h, w) and m.dtype == dtype
            assert m._base is not None and m._base.shape == (3, h + 2, rs)
            assert m.stride() == ((h + 2) * rs, rs, 1) and m.storage_offset() == rs + LEFT
            assert not m._base.any()


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("channels", [16, 5])
@pytest.mark.parametrize("width", [14, 16, 37, 64])
def test_to_planar_copies_exactly(channels, width, dtype):
    """to_planar_ of a channels-last map (C = 16 float32: the 16-pixel block path) is an exact copy; the pads stay 0."""
    h = 5
    g = torch.Generator().manual_seed(width + channels)
    src = channels_last(torch.randn(1, channels, h, width, generator=g, dtype=dtype))
    dst = native.planar_maps(channels, h, width, dtype)
    native.to_planar_(dst, src)
    assert torch.equal(dst, src[0])
    assert not planar_padding(dst).any()
    # again over the previous contents (nothing accumulates)
    src2 = channels_last(torch.randn(1, channels, h, width, generator=g, dtype=dtype))
    native.to_planar_(dst, src2)
    assert torch.equal(dst, src2[0])
    assert not planar_padding(dst).any()


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("width", [14, 16, 37])
def test_to_planar_from_channel_slices(width, dtype):
    """to_planar_ of channel slices of a wider channels-last tensor (pixel stride > C) into a slice of the maps."""
    h = 4
    big = channels_last(torch.randn(1, 32, h, width, dtype=dtype, generator=torch.Generator().manual_seed(3)))
    maps = native.planar_maps(40, h, width, dtype)
    native.to_planar_(maps[2:18], big[:, 16:])  # C = 16 at pixel stride 32: not the 16 x 16 block path
    native.to_planar_(maps[20:25], big[:, 3:8])
    want = torch.zeros(40, h, width, dtype=dtype)
    want[2:18] = big[0, 16:]
    want[20:25] = big[0, 3:8]
    assert torch.equal(maps, want)
    assert not planar_padding(maps).any()


def test_to_planar_rejects_wrong_maps():
    """to_planar_ refuses destinations that are not planar_maps slices of the source's geometry."""
    src = channels_last(torch.randn(1, 4, 5, 6))
    with pytest.raises(ValueError, match="planar_maps"):
        native.to_planar_(torch.zeros(4, 5, 6), src)  # unpadded
    with pytest.raises(ValueError, match="planar_maps"):
        native.to_planar_(native.planar_maps(4, 5, 7, torch.float32), src)  # another width
    with pytest.raises(ValueError, match="planar_maps"):
        native.to_planar_(native.planar_maps(4, 5, 6, torch.float64), src)  # another dtype
    with pytest.raises(ValueError, match="planar_maps"):
        native.to_planar_(native.planar_maps(3, 5, 6, torch.float32), src)  # too few planes


# ------------------------------------------------------------------------------------------------ planar cells
def random_cell(X: int, K: int, dtype, seed: int) -> ConvGRUCell:
    """A ConvGRUCell with weights 3x the default init (the nonlinearities leave their linear range)."""
    torch.manual_seed(seed)
    cell = ConvGRUCell(X, K).to(dtype).eval()
    with torch.no_grad():
        for conv in (cell.gates, cell.candidate):
            conv.weight.mul_(3)
            conv.bias.uniform_(-1, 1)
    return cell


SIZES = [(11, 14), (9, 65), (4, 129), (37, 70), (1, 3)]


@pytest.mark.parametrize("dtype,atol", [(torch.float64, 1e-12), (torch.float32, 1e-5)])
@pytest.mark.parametrize("X", [16, 4, 5, 3])
@pytest.mark.parametrize("K", [1, 2, 3, 4])
def test_planar_cell_equals_conv_gru_cell(K, X, dtype, atol):
    """planar_cell_ = ConvGRUCell's step, twice (state carried); h and r·h planes' pads stay 0, x is untouched."""
    cell = random_cell(X, K, dtype, seed=10 * K + X)
    ref = cell.double()  # float32 is compared with the float64 reference of the same weights and inputs
    gates = native.planar_weights(cell.gates.weight.to(dtype), cell.gates.bias.to(dtype))
    cand = native.planar_weights(cell.candidate.weight.to(dtype), cell.candidate.bias.to(dtype))
    g = torch.Generator().manual_seed(K + 7 * X)
    moved = 0.0
    for H, W in SIZES:
        # the step's layout: x, then h, r·h, u, then a guard of the next cell's planes
        maps = native.planar_maps(X + 4 * K, H, W, dtype)
        x, h, rh, u = maps[:X], maps[X : X + K], maps[X + K : X + 2 * K], maps[X + 2 * K : X + 3 * K]
        h0 = (torch.rand(1, K, H, W, generator=g, dtype=torch.float64) * 2 - 1).to(dtype)
        h.copy_(h0[0])
        state = h0.double()
        for step in range(2):
            xt = (torch.randn(1, X, H, W, generator=g, dtype=torch.float64) * 1.5).to(dtype)
            x.copy_(xt[0])
            native.planar_cell_(x, h, rh, u, gates, cand)
            with torch.no_grad():
                state = ref(xt.double(), state)
            err = (h.double() - state[0]).abs().max()
            assert err <= atol, f"{H}x{W} step {step}: {err}"
            assert torch.equal(x, xt[0])
            pad = planar_padding(maps)
            pad[X + 2 * K : X + 3 * K] = 0  # u's pads may hold garbage
            assert not pad.any(), f"{H}x{W} step {step}: nonzero padding"
        moved = max(moved, float((state - h0).abs().max()))
    assert moved > 0.3  # a real update


def test_planar_cell_separate_maps_and_rh():
    """planar_cell_ on maps of separate allocations: r·h equals σ(gates' r)·h, the state as ConvGRUCell's."""
    X, K, H, W = 5, 3, 6, 20
    cell = random_cell(X, K, torch.float64, seed=1)
    x, h, rh, u = (native.planar_maps(n, H, W, torch.float64) for n in (X, K, K, K))
    xt = torch.randn(1, X, H, W, dtype=torch.float64)
    h0 = torch.rand(1, K, H, W, dtype=torch.float64) * 2 - 1
    x.copy_(xt[0])
    h.copy_(h0[0])
    native.planar_cell_(x, h, rh, u, native.planar_weights(cell.gates.weight, cell.gates.bias),
                        native.planar_weights(cell.candidate.weight, cell.candidate.bias))
    with torch.no_grad():
        r, uu = torch.sigmoid(cell.gates(torch.cat([xt, h0], 1))).chunk(2, 1)
        want = cell(xt, h0)
    assert torch.allclose(rh, (r * h0)[0], rtol=0, atol=1e-12)
    assert torch.allclose(u, uu[0], rtol=0, atol=1e-12)
    assert torch.allclose(h, want[0], rtol=0, atol=1e-12)
    assert not planar_padding(h).any() and not planar_padding(rh).any()


def test_planar_cell_rejects_wide_states_and_wrong_maps():
    """planar_cell_: K = 5 > PLANAR_MAX_HIDDEN, a non-planar x and weights of the wrong size raise ValueError."""
    assert native.PLANAR_MAX_HIDDEN == 4
    X, H, W = 3, 4, 6
    cell = random_cell(X, 5, torch.float64, seed=0)
    gates = native.planar_weights(cell.gates.weight, cell.gates.bias)
    cand = native.planar_weights(cell.candidate.weight, cell.candidate.bias)
    x = native.planar_maps(X, H, W, torch.float64)
    h, rh, u = (native.planar_maps(5, H, W, torch.float64) for _ in range(3))
    with pytest.raises(ValueError, match="up to 4"):
        native.planar_cell_(x, h, rh, u, gates, cand)
    cell = random_cell(X, 2, torch.float64, seed=0)
    gates = native.planar_weights(cell.gates.weight, cell.gates.bias)
    cand = native.planar_weights(cell.candidate.weight, cell.candidate.bias)
    h, rh, u = (native.planar_maps(2, H, W, torch.float64) for _ in range(3))
    with pytest.raises(ValueError, match="planar_maps"):
        native.planar_cell_(torch.zeros(X, H, W, dtype=torch.float64), h, rh, u, gates, cand)
    with pytest.raises(ValueError, match="gates weight"):
        native.planar_cell_(x, h, rh, u, cand, cand)
    with pytest.raises(ValueError, match="planar_maps"):  # float32 x with float64 state
        native.planar_cell_(native.planar_maps(X, H, W, torch.float32), h, rh, u, gates, cand)


# ------------------------------------------------------------------------------------------------ planar score
@pytest.mark.parametrize("K", [1, 2, 4, 7])
def test_planar_score_equals_conv2d(K):
    """planar_score = Conv2d(K, 1, 3, padding=1) in float64 to 1e-12, into out rows of a wider tensor (the rest
    untouched)."""
    torch.manual_seed(K)
    conv = torch.nn.Conv2d(K, 1, 3, padding=1).double()
    wts = native.planar_weights(conv.weight, conv.bias)
    for H, W in SIZES:
        x = native.planar_maps(K, H, W, torch.float64)
        xt = torch.randn(1, K, H, W, dtype=torch.float64)
        x.copy_(xt[0])
        with torch.no_grad():
            want = conv(xt)[0, 0]
        wide = torch.full((H, W + 9), 5.0, dtype=torch.float64)
        native.planar_score(x, wts, wide[:, 2 : W + 2])
        assert torch.allclose(wide[:, 2 : W + 2], want, rtol=0, atol=1e-12), (H, W)
        assert (wide[:, :2] == 5).all() and (wide[:, W + 2 :] == 5).all()
        out32 = torch.empty(H, W)
        x32 = native.planar_maps(K, H, W, torch.float32)
        x32.copy_(xt[0])
        native.planar_score(x32, native.planar_weights(conv.weight.float(), conv.bias.float()), out32)
        assert (out32.double() - want).abs().max() <= 1e-5 * max(1.0, float(want.abs().max()))


def test_planar_score_rejects_wrong_out():
    """planar_score: an out of the wrong shape, with strided rows or of another dtype raises ValueError."""
    conv = torch.nn.Conv2d(2, 1, 3, padding=1)
    wts = native.planar_weights(conv.weight, conv.bias)
    x = native.planar_maps(2, 5, 6, torch.float32)
    for out in (torch.empty(5, 7), torch.empty(6, 5), torch.empty(1, 5, 6), torch.empty(6, 5).t(),
                torch.empty(5, 6, dtype=torch.float64)):
        with pytest.raises(ValueError, match="out must be"):
            native.planar_score(x, wts, out)
    with pytest.raises(ValueError, match="score conv"):
        native.planar_score(native.planar_maps(3, 5, 6, torch.float32), wts, torch.empty(5, 6))


# ------------------------------------------------------------------------------------------------ Winograd
# Bᵀ, G, Aᵀ of Winograd F(4x4, 3x3) (Lavin & Gray), written out independently of the package
WINO_BT = [[4, 0, -5, 0, 1, 0], [0, -4, -4, 1, 1, 0], [0, 4, -4, -1, 1, 0], [0, -2, -1, 2, 1, 0], [0, 2, -1, -2, 1, 0],
           [0, 4, 0, -5, 0, 1]]
WINO_G = [[1 / 4, 0, 0], [-1 / 6, -1 / 6, -1 / 6], [-1 / 6, 1 / 6, -1 / 6], [1 / 24, 1 / 12, 1 / 6],
          [1 / 24, -1 / 12, 1 / 6], [0, 0, 1]]
WINO_AT = [[1, 1, 1, 1, 1, 0], [0, 1, -1, 2, -2, 0], [0, 1, 1, 4, 4, 0], [0, 1, -1, 8, -8, 1]]


def test_winograd_weights_satisfy_the_winograd_identity():
    """winograd_weights: U (36, Cin, Cout) with Aᵀ[U ⊙ (Bᵀ d B)]A = the 4x4 cross-correlation of any 6x6 patch d."""
    BT, G, AT = (torch.tensor(m, dtype=torch.float64) for m in (WINO_BT, WINO_G, WINO_AT))
    torch.manual_seed(0)
    w = torch.randn(3, 2, 3, 3, dtype=torch.float64)  # (Cout, Cin, 3, 3)
    U = native.winograd_weights(w)
    assert U.shape == (36, 2, 3) and U.dtype == torch.float64 and U.is_contiguous()
    d = torch.randn(2, 6, 6, dtype=torch.float64)  # (Cin, 6, 6)
    V = BT @ d @ BT.T  # (Cin, 6, 6)
    M = torch.einsum("abio,iab->oab", U.reshape(6, 6, 2, 3), V)  # summed over Cin
    got = AT @ M @ AT.T  # (Cout, 4, 4)
    want = F.conv2d(d[None], w)[0]  # valid cross-correlation: (Cout, 4, 4)
    assert torch.allclose(got, want, rtol=0, atol=1e-12)
    # a single tap (o, i, ky, kx) = 1: U[6a + b, i, o] = G[a, ky] G[b, kx], zero for the other channel pairs
    one = torch.zeros(3, 2, 3, 3)
    one[2, 1, 0, 2] = 1
    U1 = native.winograd_weights(one)
    assert U1.dtype == torch.float32
    want1 = torch.zeros(36, 2, 3)
    want1[:, 1, 2] = torch.outer(G[:, 0], G[:, 2]).reshape(36).float()
    assert torch.equal(U1, want1)
    with pytest.raises(ValueError, match="3x3"):
        native.winograd_weights(torch.zeros(4, 4, 5, 5))


def winograd_case(cin: int, cout: int, H: int, W: int, dtype, bias: bool, seed: int):
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(1, cin, H, W, generator=g, dtype=torch.float64)
    w = torch.randn(cout, cin, 3, 3, generator=g, dtype=torch.float64) / (3 * cin ** 0.5)
    b = torch.randn(cout, generator=g, dtype=torch.float64) if bias else None
    want = F.conv2d(x, w, b, padding=1)
    return channels_last(x.to(dtype)), w.to(dtype), None if b is None else b.to(dtype), want


WINO_SIZES = [(1, 5), (2, 3), (7, 9), (13, 2), (11, 14), (33, 70), (1, 1), (4, 33)]


@pytest.mark.parametrize("dtype,rtol", [(torch.float64, 1e-12), (torch.float32, 1e-5)])
@pytest.mark.parametrize("cin,cout", [(16, 16), (32, 16), (32, 32), (16, 48), (64, 16)])
def test_winograd_conv3_equals_conv2d(cin, cout, dtype, rtol):
    """winograd_conv3_ = F.conv2d(x, W, bias, padding=1) for channels-last maps, with and without a bias."""
    for i, (H, W) in enumerate(WINO_SIZES):
        for bias in (True, False):
            x, w, b, want = winograd_case(cin, cout, H, W, dtype, bias, seed=100 * i + cin + cout + bias)
            out = channels_last(torch.full((1, cout, H, W), float("nan"), dtype=dtype))
            native.winograd_conv3_(x, native.winograd_weights(w), b, out)
            err = (out.double() - want).abs().max()
            assert err <= rtol * float(want.abs().max()), f"{H}x{W} bias={bias}: {err}"


@pytest.mark.parametrize("dtype,rtol", [(torch.float64, 1e-12), (torch.float32, 1e-5)])
def test_winograd_conv3_on_channel_slices(dtype, rtol):
    """winograd_conv3_ reads x = big[:, :32] / big[:, 16:] of a 48-channel map into an out slice; the rest is
    untouched."""
    g = torch.Generator().manual_seed(5)
    for H, W in ((7, 9), (12, 37)):
        big = channels_last(torch.randn(1, 48, H, W, generator=g, dtype=torch.float64))
        w = torch.randn(16, 32, 3, 3, generator=g, dtype=torch.float64) / 10
        b = torch.randn(16, generator=g, dtype=torch.float64)
        for xs in (slice(0, 32), slice(16, 48)):
            x = big.to(dtype).contiguous(memory_format=CL)[:, xs]
            want = F.conv2d(big[:, xs], w, b, padding=1)
            dst = channels_last(torch.randn(1, 48, H, W, generator=g, dtype=dtype))
            before = dst.clone()
            native.winograd_conv3_(x, native.winograd_weights(w.to(dtype)), b.to(dtype), dst[:, 16:32])
            err = (dst[:, 16:32].double() - want).abs().max()
            assert err <= rtol * float(want.abs().max()), (H, W, xs)
            assert torch.equal(dst[:, :16], before[:, :16]) and torch.equal(dst[:, 32:], before[:, 32:])


def test_winograd_conv3_rejects_wrong_channels_and_weights():
    """winograd_conv3_: channel counts not multiples of 16, a U of another shape or a bias of another size raise."""
    assert native.WINOGRAD_CHANNELS == 16
    x8 = channels_last(torch.randn(1, 8, 5, 6))
    out16 = channels_last(torch.zeros(1, 16, 5, 6))
    with pytest.raises(ValueError, match="multiples of 16"):
        native.winograd_conv3_(x8, native.winograd_weights(torch.randn(16, 8, 3, 3)), None, out16)
    x16 = channels_last(torch.randn(1, 16, 5, 6))
    with pytest.raises(ValueError, match="multiples of 16"):
        native.winograd_conv3_(x16, native.winograd_weights(torch.randn(24, 16, 3, 3)),
                               None, channels_last(torch.zeros(1, 24, 5, 6)))
    with pytest.raises(ValueError, match="U must be"):
        native.winograd_conv3_(x16, native.winograd_weights(torch.randn(32, 16, 3, 3)), None, out16)
    with pytest.raises(ValueError, match="U must be"):  # U of another dtype
        native.winograd_conv3_(x16, native.winograd_weights(torch.randn(16, 16, 3, 3).double()), None, out16)
    with pytest.raises(ValueError, match="bias"):
        native.winograd_conv3_(x16, native.winograd_weights(torch.randn(16, 16, 3, 3)), torch.zeros(8), out16)
    with pytest.raises(ValueError, match="channels-last"):
        native.winograd_conv3_(torch.randn(1, 16, 5, 6), native.winograd_weights(torch.randn(16, 16, 3, 3)),
                               None, out16)


@pytest.mark.parametrize("dtype,rtol", [(torch.float64, 1e-12), (torch.float32, 1e-5)])
def test_winograd_conv3_of_two_maps_and_relu(dtype, rtol):
    """winograd_conv3_(x, x2=...) = the conv of the channel concatenation [x, x2] (x2 a slice of another map);
    relu=True = its ReLU, exactly zero where the conv is negative."""
    g = torch.Generator().manual_seed(11)
    for H, W in ((5, 7), (9, 33)):
        a = torch.randn(1, 16, H, W, generator=g, dtype=torch.float64)
        b2 = torch.randn(1, 48, H, W, generator=g, dtype=torch.float64)
        w = torch.randn(32, 48, 3, 3, generator=g, dtype=torch.float64) / 20
        bias = torch.randn(32, generator=g, dtype=torch.float64)
        want = F.conv2d(torch.cat([a, b2[:, 16:48]], 1), w, bias, padding=1)
        U = native.winograd_weights(w.to(dtype))
        x, x2 = channels_last(a.to(dtype)), channels_last(b2.to(dtype))[:, 16:48]
        for relu in (False, True):
            out = channels_last(torch.full((1, 32, H, W), float("nan"), dtype=dtype))
            native.winograd_conv3_(x, U, bias.to(dtype), out, x2=x2, relu=relu)
            ref = want.relu() if relu else want
            assert (out.double() - ref).abs().max() <= rtol * float(want.abs().max())
            if relu:
                assert bool((out[want < -1e-3] == 0).all()) and bool((out >= 0).all())


@pytest.mark.parametrize("dtype,atol", [(torch.float64, 1e-12), (torch.float32, 2e-5)])
def test_winograd_gru_gates_and_blend_equal_a_conv_gru_cell(dtype, atol):
    """winograd_gru_gates_ then winograd_gru_blend_ = ConvGRUCell(16, 16)(x, h), in place on h, with r ⊙ h and u
    as written out, and the new state copied into the outs (the other channels of those maps untouched)."""
    for H, W, seed in ((6, 9, 0), (13, 37, 1)):
        cell = random_cell(16, 16, torch.float64, seed=seed)
        g = torch.Generator().manual_seed(seed)
        x = torch.randn(1, 16, H, W, generator=g, dtype=torch.float64)
        h0 = torch.randn(1, 16, H, W, generator=g, dtype=torch.float64)
        with torch.no_grad():
            want = cell(x, h0)
            gates = F.conv2d(torch.cat([x, h0], 1), cell.gates.weight, cell.gates.bias, padding=1)
        r, u_want = torch.sigmoid(gates[:, :16]), torch.sigmoid(gates[:, 16:])
        c = cell.to(dtype)
        xd, h = channels_last(x.to(dtype)), channels_last(h0.to(dtype))
        rh = channels_last(torch.zeros(1, 16, H, W, dtype=dtype))
        u = channels_last(torch.zeros(1, 16, H, W, dtype=dtype))
        native.winograd_gru_gates_(xd, native.winograd_weights(c.gates.weight), c.gates.bias.detach(), h, rh, u)
        assert torch.allclose(rh.double(), r * h0, rtol=0, atol=atol)
        assert torch.allclose(u.double(), u_want, rtol=0, atol=atol)
        wide = channels_last(torch.randn(1, 48, H, W, generator=g, dtype=torch.float64).to(dtype))
        before = wide.clone()
        native.winograd_gru_blend_(xd, rh, native.winograd_weights(c.candidate.weight), c.candidate.bias.detach(),
                                   u, h, (wide[:, 16:32], wide[:, 32:]))
        assert torch.allclose(h.double(), want, rtol=0, atol=atol)
        assert torch.equal(wide[:, 16:32], h) and torch.equal(wide[:, 32:], h)
        assert torch.equal(wide[:, :16], before[:, :16])
        with pytest.raises(ValueError, match="at most 2"):
            native.winograd_gru_blend_(xd, rh, native.winograd_weights(c.candidate.weight), c.candidate.bias.detach(),
                                       u, h, (wide[:, 16:32],) * 3)


def test_kernels_do_not_depend_on_the_thread_count():
    """winograd_conv3_, planar_cell_, planar_score and to_planar_ give bit-identical results on 1 and 3 threads."""
    def run():
        x, w, b, _ = winograd_case(32, 16, 9, 21, torch.float32, True, seed=1)
        out = channels_last(torch.zeros(1, 16, 9, 21))
        native.winograd_conv3_(x, native.winograd_weights(w), b, out)
        maps = native.planar_maps(16 + 3 * 4, 9, 21, torch.float32)
        native.to_planar_(maps[:16], out)
        cell = random_cell(16, 4, torch.float32, seed=2)
        h = maps[16:20]
        native.planar_cell_(maps[:16], h, maps[20:24], maps[24:28],
                            native.planar_weights(cell.gates.weight, cell.gates.bias),
                            native.planar_weights(cell.candidate.weight, cell.candidate.bias))
        score = torch.empty(9, 21)
        native.planar_score(h, native.planar_weights(torch.ones(1, 4, 3, 3), torch.zeros(1)), score)
        return out, maps[:20].clone(), score

    threads = torch.get_num_threads()
    try:
        torch.set_num_threads(1)
        one = run()
        torch.set_num_threads(3)
        three = run()
    finally:
        torch.set_num_threads(threads)
    for a, b in zip(one, three, strict=True):
        assert torch.equal(a, b)


# ------------------------------------------------------------------------------------------------ NativeGRUStep
def strong_regularizer(dtype, hidden=(16, 4, 1), seed=0) -> GRURegularizer:
    """GRURegularizer with the cells' weights 3x the default init (as test_native_sweep's step test)."""
    torch.manual_seed(seed)
    reg = GRURegularizer(hidden_channels=hidden).to(dtype).eval()
    with torch.no_grad():
        for cell in reg.cells:
            cell.gates.weight.mul_(3)
            cell.candidate.weight.mul_(3)
    return reg


def compare_step(reg, dtype, atol, H, W, **options) -> NativeGRUStep:
    """Two chunks (4 + 3 planes) of NativeGRUStep against step_chunk: the scores and the states."""
    cost = torch.rand(7, 32, H, W, dtype=dtype, generator=torch.Generator().manual_seed(1)) * 2
    with torch.no_grad():
        step = NativeGRUStep(reg, H, W, dtype, chunk=4, **options)
        cl = cost.contiguous(memory_format=CL)
        got = torch.cat([step(cl[:4]), step(cl[4:])], 1)
        state = reg.initial_state(cost[:1])
        want1, state = reg.step_chunk(cost[:4].transpose(0, 1)[None], state)
        want2, state = reg.step_chunk(cost[4:].transpose(0, 1)[None], state)
    want = torch.cat([want1, want2], 1)
    assert got.shape == want.shape == (1, 7, H, W)
    assert torch.allclose(got, want, rtol=0, atol=atol)
    assert (want[:, 1:] - want[:, :1]).abs().max() > 1e-2  # the state did change the scores
    assert len(step.state) == len(state)
    for a, b in zip(step.state, state, strict=True):
        assert a.shape == b.shape
        assert torch.allclose(a, b, rtol=0, atol=atol)
    return step


@pytest.mark.parametrize("winograd", [None, False])
@pytest.mark.parametrize("planar", [None, False])
@pytest.mark.parametrize("dtype,atol", [(torch.float64, 1e-12), (torch.float32, 2e-5)])
def test_gru_step_planar_winograd_options(dtype, atol, planar, winograd):
    """NativeGRUStep with planar / winograd on (None) or off (False) = step_chunk, scores and states, over 2 chunks."""
    reg = strong_regularizer(dtype)
    step = compare_step(reg, dtype, atol, 11, 14, planar=planar, winograd=winograd)
    # the options took effect: the paper's (4, 1) cells run planar unless switched off; the reduce conv
    # (32 -> 16) runs by Winograd unless switched off
    assert len(step.planar) == (0 if planar is False else 2)
    assert len(step.cells) == (3 if planar is False else 1)
    assert step.reduce.winograd == (winograd is None)
    # the cell forms: the first cell (16 + 16) fused by Winograd unless Winograd is off (then concatenated)
    assert isinstance(step.cells[0], FusedCell if winograd is None else ConcatCell)
    assert [cell_form(x, k) for x, k in ((16, 16), (16, 4), (4, 1))] == [FusedCell, SplitCell, SplitCell]


@pytest.mark.parametrize("dtype,atol", [(torch.float64, 1e-12), (torch.float32, 2e-5)])
def test_gru_step_all_planar_cells(dtype, atol):
    """A regularizer of hidden widths (4, 2, 1): every cell planar (the reduce's output goes planar directly)."""
    reg = strong_regularizer(dtype, hidden=(4, 2, 1), seed=3)
    step = compare_step(reg, dtype, atol, 9, 37)
    assert step.cells == [] and len(step.planar) == 3
    step = compare_step(reg, dtype, atol, 9, 37, winograd=False)
    assert step.cells == [] and not step.reduce.winograd


@pytest.mark.parametrize("dtype,atol", [(torch.float64, 1e-12), (torch.float32, 2e-5)])
def test_gru_step_odd_size_split_and_planar(dtype, atol):
    """The paper's widths on a 13x37 crop with the first cell split: Winograd on odd sizes, planar (4, 1) tails."""
    reg = strong_regularizer(dtype, seed=4)
    step = compare_step(reg, dtype, atol, 13, 37, split=[True])
    assert isinstance(step.cells[0], SplitCell) and len(step.planar) == 2
