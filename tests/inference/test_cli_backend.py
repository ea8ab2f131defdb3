"""``rmvsnet depth --backend torch|native`` write maps that agree (float32, the shipped weights), and an
impossible ``--backend native`` is a one-line error (exit 2)."""

from __future__ import annotations

import numpy as np
import pytest

from rmvsnet import native
from rmvsnet.cli import main
from rmvsnet.data.io import read_pfm


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    from rmvsnet.data.synthetic import generate_scene

    root = tmp_path_factory.mktemp("cli_backend") / "ring"
    generate_scene(root, seed=3, num_views=3, size=(96, 64), kind="ring", num_depth=16)
    return root


@pytest.mark.skipif(not native.available(), reason=f"native kernels: {native.disabled_reason()}")
def test_depth_backends_agree(scene, tmp_path, capsys):
    outs = {}
    for backend in ("torch", "native"):
        out = tmp_path / backend
        args = ["depth", str(scene), "-o", str(out), "--ref", "0", "--views", "3", "--num-depth", "16",
                "--no-refine", "--backend", backend, "--device", "cpu", "--threads", "1"]
        assert main(args) == 0, capsys.readouterr().err
        outs[backend] = (read_pfm(out / "depths" / "00000000_init.pfm"), read_pfm(out / "depths" / "00000000_prob.pfm"))
    (dt, pt), (dn, pn) = outs["torch"], outs["native"]
    # the same depth (sub-plane: the same winner and window, float32 scores that differ by rounding) at 99.5 %
    # of the pixels; the rest a near-tie that rounding swapped
    same = np.isclose(dt, dn, rtol=1e-4, atol=0)
    dprob = np.abs(pt - pn)[same].max()
    print(f"depth --backend torch vs native: the same depth at {same.mean():.4f} of the pixels, |Δprob| {dprob:.1e}")
    assert same.mean() >= 0.995 and dprob <= 1e-4


def test_native_backend_where_it_cannot_run_is_an_error(scene, tmp_path, capsys, monkeypatch):
    from rmvsnet.inference import select

    monkeypatch.setattr(select, "native_unsupported", lambda *a: "disabled by RMVSNET_NATIVE")
    args = ["depth", str(scene), "-o", str(tmp_path / "o"), "--ref", "0", "--views", "3", "--num-depth", "8",
            "--no-refine", "--backend", "native"]
    assert main(args) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "--backend native: disabled by RMVSNET_NATIVE" in err, err
