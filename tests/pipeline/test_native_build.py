"""How ``rmvsnet.native`` is built and called: the instruction set chosen by the package (not ``-march=native``),
the fallback to a portable build when the compiler rejects the ISA's flags (and that build's results against
torch's), tensors on another device refused before any C runs, and ``NativeGRUStep``'s buffers as its cell
classes report them (the memory model's input)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from rmvsnet import native
from rmvsnet.inference.native_step import NativeGRUStep, PlanarCell
from rmvsnet.models import GRURegularizer

pytestmark = pytest.mark.skipif(not native.available(), reason=f"native kernels: {native.disabled_reason()}")

REPO = Path(__file__).resolve().parents[2]


def test_isa_choice_and_flags(monkeypatch):
    """isa() follows RMVSNET_NATIVE_ISA (an unknown value is an error); each ISA's first flag set names its vector
    length, none relies on -march=native, and the library loaded here was built with one of them."""
    for name, vl in (("avx512", 16), ("avx2", 8), ("generic", 4)):
        monkeypatch.setenv("RMVSNET_NATIVE_ISA", name)
        assert native.isa() == name
        first = native._candidates()[0]
        assert f"-DVL={vl}" in first and "-march=native" not in first
        assert native._candidates()[-1][-1] == "-DVL=4"  # the portable build is always the last resort
    paths = {str(native._path_for(f)) for f in native._candidates()}
    assert len(paths) == len(native._candidates())  # the cache is keyed by the flags
    monkeypatch.setenv("RMVSNET_NATIVE_ISA", "sse9")
    with pytest.raises(ValueError, match="RMVSNET_NATIVE_ISA"):
        native.isa()
    monkeypatch.delenv("RMVSNET_NATIVE_ISA")
    flags = native.build_flags()
    assert any(f.startswith("-DVL=") for f in flags) and "-march=native" not in flags
    assert native.library_path().is_file()


PORTABLE_CHECK = """
import torch, torch.nn.functional as F
from rmvsnet import native
from rmvsnet.inference.native_step import NativeGRUStep
from rmvsnet.models import GRURegularizer
assert native.available(), native.disabled_reason()
print(" ".join(native.build_flags()))
print(native.library_path().name)
g = torch.Generator().manual_seed(0)
x = torch.randn(1, 32, 9, 13, generator=g, dtype=torch.float64)
w = torch.randn(16, 32, 3, 3, generator=g, dtype=torch.float64) * 0.1
b = torch.randn(16, generator=g, dtype=torch.float64)
out = torch.empty(1, 16, 9, 13, dtype=torch.float64).contiguous(memory_format=torch.channels_last)
native.winograd_conv3_(x.contiguous(memory_format=torch.channels_last), native.winograd_weights(w), b, out)
print((out - F.conv2d(x, w, b, padding=1)).abs().max().item())
torch.manual_seed(1)
reg = GRURegularizer().eval()
cost = torch.rand(5, 32, 11, 21, generator=g) * 2
with torch.no_grad():
    got = NativeGRUStep(reg, 11, 21, torch.float32, chunk=5)(cost.contiguous(memory_format=torch.channels_last))
    want, _ = reg.double().step_chunk(cost.double().transpose(0, 1)[None], reg.initial_state(cost[:1].double()))
print((got.double() - want).abs().max().item())
"""


def test_portable_build_when_the_isa_flags_fail(tmp_path):
    """A compiler that rejects every ISA flag: the package falls back to the portable build (4-float vectors),
    caches it under its own key, and its Winograd conv (float64) and GRU step (float32) match torch's."""
    cc = tmp_path / "cc"
    log = tmp_path / "cc.log"
    cc.write_text(f"#!/bin/sh\necho \"$@\" >> {log}\n"
                  "for a in \"$@\"; do case \"$a\" in -march=*|-mavx*) echo \"cc: error: unknown $a\" >&2; exit 1;; "
                  "esac; done\nexec cc \"$@\"\n")
    cc.chmod(0o755)
    env = {**os.environ, "PYTHONPATH": str(REPO), "RMVSNET_CACHE_DIR": str(tmp_path / "cache"), "CC": str(cc)}
    env.pop("RMVSNET_NATIVE_ISA", None)
    proc = subprocess.run([sys.executable, "-c", PORTABLE_CHECK], capture_output=True, text=True, env=env,
                          timeout=600)
    assert proc.returncode == 0, proc.stderr
    flags, library, conv_err, step_err = proc.stdout.splitlines()
    print(f"portable build: {flags}; Winograd float64 max |diff| {conv_err}, GRU step float32 {step_err}")
    assert "-DVL=4" in flags.split() and "-march" not in flags
    tried = log.read_text().splitlines()
    assert len(tried) == len(native._candidates())  # every ISA flag set was tried, best first
    if native.isa() != "generic":
        assert "-DVL=4" not in tried[0]
    assert [p.name for p in (tmp_path / "cache" / "native").iterdir()] == [library]  # no failed builds left
    assert float(conv_err) < 1e-12
    assert float(step_err) < 2e-5


def test_tensors_on_another_device_are_refused_before_c():
    """Homographies, outputs, weights or biases on another device (here "meta", which has no memory) raise
    ValueError in the wrapper: their pointers would crash the kernels."""
    meta = dict(device="meta")
    f = torch.zeros(1, 4, 4, 32).permute(0, 3, 1, 2)[0]
    with pytest.raises(ValueError, match="on the CPU"):
        native.variance_cost_nhwc(f, [f], torch.zeros(1, 1, 3, 3, **meta), torch.empty(1, 4, 4, 32))
    with pytest.raises(ValueError, match="on the CPU"):
        native.variance_cost_nhwc(f, [f], torch.zeros(1, 1, 3, 3), torch.empty(1, 4, 4, 32, **meta))
    x = torch.zeros(1, 16, 5, 6).contiguous(memory_format=torch.channels_last)
    out = torch.zeros(1, 16, 5, 6).contiguous(memory_format=torch.channels_last)
    U = native.winograd_weights(torch.zeros(16, 16, 3, 3))
    with pytest.raises(ValueError, match="on the CPU"):
        native.winograd_conv3_(x, U.to("meta"), None, out)
    with pytest.raises(ValueError, match="on the CPU"):
        native.winograd_conv3_(x, U, torch.zeros(16, **meta), out)
    maps = native.planar_maps(7, 5, 6, torch.float32)
    wt, b = native.planar_weights(torch.zeros(1, 1, 3, 3), None)
    with pytest.raises(ValueError, match="on the CPU"):
        native.planar_score(maps[:1], (wt.to("meta"), b), torch.empty(5, 6))
    with pytest.raises(ValueError, match="on the CPU"):
        native.planar_score(maps[:1], (wt, b), torch.empty(5, 6, **meta))
    gates = native.planar_weights(torch.zeros(2, 2, 3, 3), torch.zeros(2))
    cand = native.planar_weights(torch.zeros(1, 2, 3, 3), torch.zeros(1))
    with pytest.raises(ValueError, match="on the CPU"):
        native.planar_cell_(maps[:1], maps[1:2], maps[2:3], maps[3:4], (gates[0].to("meta"), gates[1]), cand)


def _held_elements(step: NativeGRUStep) -> int:
    """Elements of the per-pixel maps a step holds: every tensor reachable from it, but the weights, counted once
    per storage."""
    weights = {"gates", "candidate", "U", "bias", "weight", "score"}
    storages: dict[int, int] = {}

    def visit(obj) -> None:
        if isinstance(obj, torch.Tensor):
            storages[obj.untyped_storage().data_ptr()] = obj.untyped_storage().nbytes() // obj.element_size()
        elif isinstance(obj, (list, tuple)):
            for o in obj:
                visit(o)
        elif type(obj).__module__.startswith("rmvsnet."):  # the step's cells and convs
            for name, v in vars(obj).items():
                if name not in weights:
                    visit(v)

    for name, v in vars(step).items():
        if name not in weights:
            visit(v)
    return sum(storages.values())


@pytest.mark.parametrize("hidden", [(16, 4, 1), (4, 2, 1)])
def test_step_buffers_are_what_the_cells_report(hidden):
    """What NativeGRUStep holds after a chunk, plus that chunk's scores, is NativeGRUStep.buffer_elements (the
    memory model's count, summed from each cell class's own report), to the element."""
    h, w, chunk = 13, 37, 4
    reg = GRURegularizer(hidden_channels=hidden).eval()
    with torch.no_grad():
        step = NativeGRUStep(reg, h, w, torch.float32, chunk=chunk)
        scores = step(torch.rand(chunk, 32, h, w).contiguous(memory_format=torch.channels_last))
    held = _held_elements(step) + scores.numel()
    want = NativeGRUStep.buffer_elements(reg.reduce.weight.shape[0], hidden, chunk, h, w)
    print(f"hidden {hidden}: held {held} elements, reported {want}")
    assert held == want
    assert all(isinstance(c, PlanarCell) for c in step.planar) and len(step.planar) == sum(k <= 4 for k in hidden)
