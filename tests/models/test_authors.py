"""The authors' released architecture (rmvsnet.models.authors) and their converted DTU weights."""

from __future__ import annotations

import math
import runpy
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from _rigs import subplane_depth

from rmvsnet.errors import InputError
from rmvsnet.models import build_model
from rmvsnet.models.authors import (
    AuthorsGRURegularizer,
    AuthorsRMVSNet,
    GNConvGRUCell,
    SameConv2d,
    SameConvTranspose2d,
    UNetFeatureNet,
    release_feature_intrinsics,
)
from rmvsnet.weights import load_pretrained, load_state, load_weights_option, save_weights, shipped_path

ROOT = Path(__file__).resolve().parents[2]
AUTHORS_SRC = ROOT.parent / "shared" / "weights" / "authors_dtu" / "RMVSNet-pretrained.pth"
f64 = torch.float64


# ---------------------------------------------------------------------------------------------- padding
def brute_conv(x: np.ndarray, w: np.ndarray, stride: int, top: int, left: int, out_hw) -> np.ndarray:
    """Direct float64 cross-correlation: out[o, i, j] = Σ w[o, c, a, b] · x[c, i·s + a − top, j·s + b − left],
    zero outside x."""
    C, H, W = x.shape
    O, _, k, _ = w.shape
    out = np.zeros((O,) + tuple(out_hw))
    for i in range(out_hw[0]):
        for j in range(out_hw[1]):
            for a in range(k):
                for b in range(k):
                    y, xx = i * stride + a - top, j * stride + b - left
                    if 0 <= y < H and 0 <= xx < W:
                        out[:, i, j] += w[:, :, a, b] @ x[:, y, xx]
    return out


# TensorFlow 'SAME' (tf.nn.conv2d docs): out = ceil(in / s), pad_total = max((out-1)·s + k − in, 0),
# pad_before = pad_total // 2; written out per case so the table is independent of same_padding().
SAME_CASES = [  # (size, kernel, stride, pad_before)
    (8, 3, 2, 0), (8, 5, 2, 1), (7, 3, 2, 1), (7, 5, 2, 2), (9, 3, 1, 1), (6, 5, 1, 2), (10, 5, 2, 1),
]


@pytest.mark.parametrize(("size", "k", "s", "before"), SAME_CASES)
def test_same_conv_matches_tensorflow_padding(size, k, s, before):
    g = torch.Generator().manual_seed(size * 10 + k)
    conv = SameConv2d(2, 3, k, stride=s).double()
    with torch.no_grad():
        conv.weight.copy_(torch.randn(conv.weight.shape, generator=g, dtype=f64))
    H, W = size, size + 1
    x = torch.randn(1, 2, H, W, generator=g, dtype=f64)
    out = conv(x)[0].detach().numpy()
    oh, ow = math.ceil(H / s), math.ceil(W / s)
    left = max((ow - 1) * s + k - W, 0) // 2
    ref = brute_conv(x[0].numpy(), conv.weight.detach().numpy(), s, before, left, (oh, ow))
    assert out.shape == ref.shape
    np.testing.assert_allclose(out, ref, rtol=0, atol=1e-12)


@pytest.mark.parametrize(("h", "w", "k"), [(4, 5, 3), (3, 3, 3), (5, 2, 5)])
def test_transposed_conv_is_the_adjoint_of_the_same_conv(h, w, k):
    """TF's conv2d_transpose(SAME) is the gradient of conv2d(SAME): <T x, y> = <x, C y> for all x, y."""
    g = torch.Generator().manual_seed(h * 7 + w)
    up = SameConvTranspose2d(4, 3, k, stride=2).double()
    down = SameConv2d(3, 4, k, stride=2).double()
    with torch.no_grad():
        up.weight.copy_(torch.randn(up.weight.shape, generator=g, dtype=f64))  # (in 4, out 3, k, k)
        down.weight.copy_(up.weight)  # as a conv: (out 4, in 3, k, k)
    x = torch.randn(2, 4, h, w, generator=g, dtype=f64)
    y = torch.randn(2, 3, 2 * h, 2 * w, generator=g, dtype=f64)
    with torch.no_grad():
        tx, cy = up(x), down(y)
    assert tx.shape == y.shape
    lhs, rhs = (tx * y).sum(), (x * cy).sum()
    assert abs(float(lhs - rhs)) < 1e-10 * max(1.0, abs(float(lhs)))
    # and explicitly for k = 3: the first output row/column gets only kernel tap 0 of input row/column 0
    if k == 3:
        first = torch.einsum("bi,io->bo", x[:, :, 0, 0], up.weight[:, :, 0, 0])
        torch.testing.assert_close(tx[:, :, 0, 0], first, rtol=0, atol=1e-12)


def test_feature_net_layer_shapes_and_input_sizes():
    net = UNetFeatureNet().eval()
    seen = {}
    for name in ("full", "down1", "down2", "down3", "down4", "up3", "up2", "up1", "up0"):
        getattr(net, name).register_forward_hook(lambda m, i, o, name=name: seen.__setitem__(name, tuple(o.shape)))
    for idx in range(len(net.head)):
        net.head[idx].register_forward_hook(lambda m, i, o, idx=idx: seen.__setitem__(f"head.{idx}", tuple(o.shape)))
    H, W = 48, 80
    with torch.no_grad():
        out = net(torch.rand(2, 3, H, W))
    want = {"full": (8, H, W), "down1": (16, H // 2, W // 2), "down2": (32, H // 4, W // 4),
            "down3": (64, H // 8, W // 8), "down4": (128, H // 16, W // 16), "up3": (64, H // 8, W // 8),
            "up2": (32, H // 4, W // 4), "up1": (16, H // 2, W // 2), "up0": (8, H, W),
            "head.0": (16, H // 2, W // 2), "head.1": (16, H // 2, W // 2), "head.2": (16, H // 2, W // 2),
            "head.3": (32, H // 4, W // 4), "head.4": (32, H // 4, W // 4), "head.5": (32, H // 4, W // 4)}
    assert seen == {k: (2, *v) for k, v in want.items()}
    assert out.shape == (2, 32, H // 4, W // 4)
    # kernels and strides of the release (5x5 stride 2 in the head, 3x3 stride 2 in the encoder)
    assert net.head[0].conv.kernel_size == (5, 5) and net.head[0].conv.stride == (2, 2)
    assert net.down1[0].conv.kernel_size == (3, 3) and net.down1[0].conv.stride == (2, 2)
    assert net.head[5].bias is None and net.full[0].norm.num_groups == 1 and net.down4[0].norm.num_groups == 16
    with torch.no_grad():  # multiples of 4 but not of 16: padded inside, features cropped back
        assert net(torch.rand(1, 3, 44, 68)).shape == (1, 32, 11, 17)
    with pytest.raises(InputError, match="multiples of 4"):
        net(torch.rand(1, 3, 42, 64))


def test_images_are_standardised_per_channel():
    """A per-channel gain and offset (white balance / exposure) leaves the features unchanged."""
    net = UNetFeatureNet().double().eval()
    x = torch.rand(1, 3, 32, 32, dtype=f64)
    gain, offset = torch.tensor([1.7, 0.6, 1.2], dtype=f64), torch.tensor([0.1, -0.05, 0.2], dtype=f64)
    with torch.no_grad():
        torch.testing.assert_close(net(x * gain[:, None, None] + offset[:, None, None]), net(x), rtol=1e-6, atol=1e-6)


# ---------------------------------------------------------------------------------------------- GRU cell
def _conv_by_hand(x: torch.Tensor, w: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """'same' 3×3 convolution as explicit patch sums (float64), independent of F.conv2d."""
    B, C, H, W = x.shape
    xp = F.pad(x, (1, 1, 1, 1))
    out = b[None, :, None, None].expand(B, -1, H, W).clone()
    for a in range(3):
        for c in range(3):
            out = out + torch.einsum("oc,bchw->bohw", w[:, :, a, c], xp[:, :, a : a + H, c : c + W])
    return out


def _group_norm_one_group(x: torch.Tensor, gamma: torch.Tensor, beta: torch.Tensor, eps: float = 1e-5):
    mu = x.mean(dim=(1, 2, 3), keepdim=True)
    var = ((x - mu) ** 2).mean(dim=(1, 2, 3), keepdim=True)
    return (x - mu) / torch.sqrt(var + eps) * gamma[None, :, None, None] + beta[None, :, None, None]


def test_gn_convgru_cell_matches_the_formula():
    g = torch.Generator().manual_seed(3)
    cell = GNConvGRUCell(5, 3).double()
    with torch.no_grad():
        for p in cell.parameters():
            p.copy_(torch.randn(p.shape, generator=g, dtype=f64) * 0.5)
    x = torch.randn(2, 5, 6, 7, generator=g, dtype=f64)
    h = torch.randn(2, 3, 6, 7, generator=g, dtype=f64)
    sig = lambda t: 1 / (1 + torch.exp(-t))  # noqa: E731
    gates = _conv_by_hand(torch.cat([x, h], 1), cell.gates.weight, cell.gates.bias)
    r = sig(_group_norm_one_group(gates[:, :3], cell.reset_norm.weight, cell.reset_norm.bias))
    u = sig(_group_norm_one_group(gates[:, 3:], cell.update_norm.weight, cell.update_norm.bias))
    pre = _conv_by_hand(torch.cat([x, r * h], 1), cell.candidate.weight, cell.candidate.bias)
    c = torch.tanh(_group_norm_one_group(pre, cell.candidate_norm.weight, cell.candidate_norm.bias))
    want = u * h + (1 - u) * c
    with torch.no_grad():
        torch.testing.assert_close(cell(x, h), want, rtol=1e-10, atol=1e-12)


def test_regularizer_negates_the_cost_and_stacks_16_4_2():
    reg = AuthorsGRURegularizer().double()
    assert [c.hidden_channels for c in reg.cells] == [16, 4, 2] and reg.score.in_channels == 2
    cost = torch.rand(1, 32, 3, 5, 6, dtype=f64)
    state = reg.initial_state(cost[:, :, 0])
    with torch.no_grad():
        x = -cost[:, :, 0]
        hs = []
        for cell, h in zip(reg.cells, state, strict=True):
            x = cell(x, h)
            hs.append(x)
        score, new_state = reg.step(cost[:, :, 0], state)
        torch.testing.assert_close(score, reg.score(hs[-1])[:, 0], rtol=0, atol=1e-12)
        for got, want in zip(new_state, hs, strict=True):
            torch.testing.assert_close(got, want, rtol=0, atol=1e-12)


# ---------------------------------------------------------------------------------------------- weights
def test_shipped_weights_load_strictly():
    model = load_pretrained("authors-dtu")
    assert isinstance(model, AuthorsRMVSNet) and not model.training and model.tileable is False
    state = load_state(shipped_path("authors-dtu"), "authors-dtu")
    assert len(state) == 126 and sum(t.numel() for t in state.values()) == 799_365
    assert all(t.dtype == torch.float32 and bool(torch.isfinite(t).all()) for t in state.values())
    fresh = AuthorsRMVSNet()
    missing, unexpected = fresh.load_state_dict(state, strict=True)
    assert not missing and not unexpected
    meta = torch.load(shipped_path("authors-dtu"), map_location="cpu", weights_only=True)["meta"]
    # the sha256 of the authors' PyTorch port (RMVSNet-pretrained.pth) the file was converted from
    assert meta["source_sha256"] == "544dca49d1ebc560615e2ea0ac6ef0101ab7489c46e92e4a3b591155f4eec331"
    assert (ROOT / "rmvsnet" / "weights" / "LICENSE.authors_dtu").read_text().count("Copyright (c) 2019") == 1


def test_weights_option_names_and_wrong_files(tmp_path):
    assert load_weights_option("gru", "authors-dtu").regularizer_name == "authors-dtu"
    assert load_weights_option("gru", str(shipped_path("authors-dtu"))).regularizer_name == "authors-dtu"
    with pytest.raises(InputError, match="model of its own"):
        load_weights_option("wta", "authors-dtu")
    wta = tmp_path / "wta.pt"
    save_weights(wta, build_model("wta"), "wta")
    with pytest.raises(InputError, match="'wta' regularizer, not 'authors-dtu'"):
        load_pretrained("authors-dtu", wta)
    # a Lightning checkpoint of the fine-tuned authors' model loads as that model, its own weights
    net = load_pretrained("authors-dtu")
    with torch.no_grad():
        next(net.parameters()).add_(0.25)
    ckpt = tmp_path / "ft.ckpt"
    torch.save({"state_dict": {f"model.{k}": v for k, v in net.state_dict().items()},
                "hyper_parameters": {"regularizer": "authors-dtu"}}, ckpt)
    loaded = load_weights_option("gru", str(ckpt))
    assert loaded.regularizer_name == "authors-dtu"
    torch.testing.assert_close(next(loaded.parameters()), next(net.parameters()), rtol=0, atol=0)
    port = tmp_path / "port.pth"  # a plain state dict with the port's names points at the converter
    torch.save({"feature_extractor.conv0_1.0.weight": torch.zeros(1), "gru1.gate_conv.weight": torch.zeros(1)}, port)
    with pytest.raises(InputError, match="convert_authors_weights"):
        load_weights_option("gru", str(port))


@pytest.mark.skipif(not AUTHORS_SRC.exists(), reason="the authors' original weights are not on this machine")
def test_conversion_reproduces_the_shipped_file(tmp_path, monkeypatch):
    out = tmp_path / "converted.pt"
    monkeypatch.setattr(sys, "argv", ["convert_authors_weights.py", str(AUTHORS_SRC), str(out)])
    with pytest.raises(SystemExit) as done:
        runpy.run_path(str(ROOT / "scripts" / "convert_authors_weights.py"), run_name="__main__")
    assert done.value.code == 0
    new, shipped = load_state(out, "authors-dtu"), load_state(shipped_path("authors-dtu"), "authors-dtu")
    assert new.keys() == shipped.keys()
    for k in new:  # the same float32 values copied by the same script: equal to the bit
        torch.testing.assert_close(new[k], shipped[k], rtol=0, atol=0)
    src = torch.load(AUTHORS_SRC, map_location="cpu", weights_only=True)
    assert len(src) == 126  # every source tensor used once (the script loads strictly)
    torch.testing.assert_close(shipped["net.regularizer.score.weight"], src["prob_conv.weight"], rtol=0, atol=0)


# ---------------------------------------------------------------------------------------------- inference
def test_release_intrinsics_are_a_plain_quarter():
    K = torch.tensor([[[300.0, 0.0, 160.0], [0.0, 310.0, 120.0], [0.0, 0.0, 1.0]]])
    Kf = release_feature_intrinsics(K)
    want = torch.tensor([[[75.0, 0.0, 40.0], [0.0, 77.5, 30.0], [0.0, 0.0, 1.0]]])
    torch.testing.assert_close(Kf, want, rtol=0, atol=1e-6)


@pytest.mark.parametrize("direction", ["forward", "backward"])
def test_streaming_infer_equals_softmax_of_forward(direction, plane_scene):
    scene = plane_scene  # 4 views, 64x80
    model = load_pretrained("authors-dtu").double()
    D = 24
    depths = torch.linspace(scene.depth_min, scene.depth_max, D, dtype=f64)[None]
    with torch.no_grad():
        logits = model(scene.images, scene.K, scene.E, depths, (direction,))[0]  # (1, D, 16, 20)
        out = model.infer(scene.images, scene.K, scene.E, depths, direction=direction, chunk=5)
    prob = torch.softmax(logits, 1)
    top2 = logits.topk(2, dim=1).values
    clear = (top2[:, 0] - top2[:, 1]) > 1e-9  # ties aside (none expected in float64)
    assert clear.float().mean() > 0.99
    assert bool((out["index"] == logits.argmax(1))[clear].all())
    torch.testing.assert_close(out["depth"][clear], subplane_depth(logits, depths)[clear], rtol=0, atol=1e-9)
    # float64, same scores: the online log-sum-exp agrees with the softmax to rounding
    torch.testing.assert_close(out["prob"], prob.max(1).values, rtol=1e-9, atol=1e-12)


def test_authors_weights_on_a_generated_scene(tmp_path):
    from rmvsnet.data.scene import Scene
    from rmvsnet.data.synthetic import generate_scene
    from rmvsnet.pipeline.depth import DepthOptions
    from rmvsnet.pipeline.depth_eval import evaluate_scene_depths, mean_metrics

    root = generate_scene(tmp_path / "s", seed=9100, num_views=6, size=(160, 128), kind="ring", num_depth=48,
                          gt_points=5000)
    scene = Scene.from_folder(root)
    opts = DepthOptions(num_views=5, num_depth=48, refine=False)
    authors = mean_metrics(evaluate_scene_depths(scene, load_pretrained("authors-dtu"), opts, views=[0, 2, 4]))
    tuned = mean_metrics(evaluate_scene_depths(scene, load_weights_option("gru", "authors-synthetic"), opts,
                                               views=[0, 2, 4]))
    torch.manual_seed(0)
    random = mean_metrics(evaluate_scene_depths(scene, AuthorsRMVSNet().eval(), opts, views=[0, 2, 4]))
    print("authors", authors, "fine-tuned", tuned, "random", random)
    # measured (ring seeds 9100-9102, views 0/2/4): authors 0.65-0.73, random weights 0.04-0.14 within 2 intervals;
    # seed 9100: authors 0.677, authors-synthetic 0.754, random 0.063
    assert authors["within_2_interval"] > 0.5
    assert authors["within_2_interval"] > random["within_2_interval"] + 0.3
    assert tuned["within_2_interval"] > random["within_2_interval"] + 0.3


def test_cli_depth_with_the_fine_tuned_authors_weights(tmp_path, capsys):
    """``rmvsnet depth SCENE --weights authors-synthetic`` through the CLI: maps written, and the view's record
    names the authors' architecture with weights other than the release's."""
    import json

    from rmvsnet.cli import main
    from rmvsnet.data.synthetic import generate_scene

    root = generate_scene(tmp_path / "s", seed=9101, num_views=4, size=(160, 128), kind="ring", num_depth=32,
                          gt_points=2000)
    models = {}
    for name in ("authors-synthetic", "authors-dtu"):
        out = tmp_path / name
        rc = main(["depth", str(root), "-o", str(out), "--weights", name, "--no-refine", "--ref", "0",
                   "--num-depth", "32", "--views", "3"])
        err = capsys.readouterr().err
        assert rc == 0, err
        assert (out / "depths" / "00000000_init.pfm").is_file() and (out / "depths" / "00000000_init.png").is_file()
        models[name] = json.loads((out / "depths" / "00000000_record.json").read_text())["model"]
    assert models["authors-synthetic"]["name"] == models["authors-dtu"]["name"] == "authors-dtu"
    assert models["authors-synthetic"]["architecture"] == models["authors-dtu"]["architecture"]
    assert models["authors-synthetic"]["weights"] != models["authors-dtu"]["weights"]


def test_fine_tuned_authors_weights_ship():
    """``--weights authors-synthetic``: the authors' network with their DTU weights fine-tuned on generated scenes
    and temperature-calibrated, shipped beside the release and loading into the same architecture."""
    from rmvsnet.weights import NAMED_WEIGHTS

    assert NAMED_WEIGHTS["authors-synthetic"][0] == "authors-dtu"
    tuned = load_weights_option("gru", "authors-synthetic")
    assert isinstance(tuned, AuthorsRMVSNet) and not tuned.training
    path = shipped_path("authors-dtu").with_name(NAMED_WEIGHTS["authors-synthetic"][1])
    raw = torch.load(path, map_location="cpu", weights_only=True)
    assert raw["regularizer"] == "authors-dtu"
    release = load_pretrained("authors-dtu").state_dict()
    got = tuned.state_dict()
    assert set(got) == set(release)
    # trained: every layer kind moved from the release (the features and the GRU cells, not only the score conv)
    moved = [k for k in got if not torch.allclose(got[k], release[k], rtol=0, atol=1e-6)]
    assert any(".feature_net." in k for k in moved) and any(".regularizer.cells." in k for k in moved), moved[:5]
    meta = raw["meta"]
    assert 0.2 < meta["temperature"] < 5.0 and "training" in meta
    assert meta["chosen_on"]["seeds"] == [40010, 40011, 40012, 40013, 40014]  # tuning seeds, never held-out ones
    assert (ROOT / "rmvsnet" / "weights" / "LICENSE.authors_dtu").read_text().count(path.name) >= 1
    with pytest.raises(InputError, match="model of its own"):
        load_weights_option("spatial", "authors-synthetic")
