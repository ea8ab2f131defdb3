"""The backend choice (one place: device, model, a measurement cached per CPU/torch/threads/architecture) and
the device option (``auto`` | ``cpu`` | ``cuda``; ``cuda`` without CUDA a one-line InputError, exit 2 on the
command line)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from _rigs import random_model

from rmvsnet import native
from rmvsnet.errors import InputError
from rmvsnet.inference import choose_backend, native_unsupported, resolve_device
from rmvsnet.inference import select as sel

REPO = Path(__file__).resolve().parents[2]
needs_native = pytest.mark.skipif(not native.available(), reason=f"native kernels: {native.disabled_reason()}")
no_cuda = pytest.mark.skipif(torch.cuda.is_available(), reason="checks the error on a machine without CUDA")


@pytest.fixture
def fresh_cache(tmp_path, monkeypatch):
    """An empty kernel cache for the choice (the compiled kernels stay where they are) and no memo."""
    monkeypatch.setattr(sel, "backend_cache_path", lambda: tmp_path / "backend-choice.json")
    monkeypatch.setattr(sel, "_memo", {})
    return tmp_path / "backend-choice.json"


def test_forced_and_impossible_choices(fresh_cache):
    model = random_model(0, dtype=torch.float32)
    assert choose_backend(model, "cpu", torch.float32, "torch") == "torch"
    assert choose_backend(model, "cuda", torch.float32, "auto") == "torch"  # decided without touching CUDA
    assert choose_backend(model, "cpu", torch.float16, "auto") == "torch"
    with pytest.raises(InputError, match="--backend native: the native kernels run on the CPU only"):
        choose_backend(model, "cuda", torch.float32, "native")
    with pytest.raises(InputError, match="--backend must be one of auto, torch, native"):
        choose_backend(model, "cpu", torch.float32, "fast")
    model.tileable = False
    assert "untiled" in native_unsupported(model, "cpu", torch.float32)
    assert choose_backend(model, "cpu", torch.float32, "auto") == "torch"
    assert not fresh_cache.exists()  # nothing was measured for any of these


@needs_native
def test_auto_measures_once_and_caches(fresh_cache, monkeypatch):
    model = random_model(0, dtype=torch.float32)
    pick = choose_backend(model, "cpu", torch.float32, "auto")
    data = json.loads(fresh_cache.read_text())
    (entry,) = data.values()
    print(f"auto picks {pick}: {entry}")
    assert entry["backend"] == pick
    spp = entry["seconds_per_plane"]
    assert set(spp) == {"torch", "native"} and all(v > 0 for v in spp.values())
    assert pick == min(spp, key=spp.get)  # the faster of the two
    assert entry["torch"] == torch.__version__ and entry["threads"] == torch.get_num_threads()

    def no_measuring(*a, **kw):
        raise AssertionError("measured again")

    monkeypatch.setattr(sel, "measure_backends", no_measuring)
    sel._memo.clear()
    assert choose_backend(model, "cpu", torch.float32, "auto") == pick  # from the file
    # the file decides: a cached entry is honoured as it stands
    key = next(iter(data))
    other = "torch" if pick == "native" else "native"
    fresh_cache.write_text(json.dumps({key: {**entry, "backend": other}}))
    sel._memo.clear()
    assert choose_backend(model, "cpu", torch.float32, "auto") == other
    # another architecture is another key: it would be measured
    sel._memo.clear()
    with pytest.raises(AssertionError, match="measured again"):
        choose_backend(random_model(0, dtype=torch.float32, gru_hidden_channels=(16, 4, 2)), "cpu", torch.float32)


def run_python(code: str, **env) -> subprocess.CompletedProcess:
    full = {**os.environ, "PYTHONPATH": str(REPO), **env}
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=full, timeout=300)


def test_switched_off_kernels_force_torch(tmp_path):
    code = ("import torch; from rmvsnet.models import RMVSNet; from rmvsnet.inference import choose_backend\n"
            "m = RMVSNet().eval(); print(choose_backend(m, 'cpu', torch.float32, 'auto'))\n"
            "try: choose_backend(m, 'cpu', torch.float32, 'native')\n"
            "except Exception as e: print(type(e).__name__, e)")
    proc = run_python(code, RMVSNET_NATIVE="0", RMVSNET_CACHE_DIR=str(tmp_path))
    assert proc.returncode == 0, proc.stderr
    auto, forced = proc.stdout.splitlines()
    assert auto == "torch"
    assert forced == "InputError --backend native: disabled by RMVSNET_NATIVE"
    assert not any(tmp_path.iterdir())  # nothing measured, nothing compiled


def test_resolve_device():
    assert resolve_device("cpu") == torch.device("cpu")
    assert resolve_device("auto").type == ("cuda" if torch.cuda.is_available() else "cpu")
    with pytest.raises(InputError, match="--device must be one of"):
        resolve_device("tpu")


@no_cuda
def test_cuda_without_cuda_is_a_one_line_error():
    with pytest.raises(InputError, match="CUDA is not available") as e:
        resolve_device("cuda")
    assert "\n" not in str(e.value)


@no_cuda
@pytest.mark.parametrize("command", [
    ["depth", "SCENE", "-o", "OUT"], ["reconstruct", "SCENE", "-o", "OUT"], ["demo", "-o", "OUT"],
    ["evaluate", "A.ply", "B.ply"],
])
def test_cli_device_cuda_without_cuda_exits_2(command, tmp_path, capsys):
    """Before any file is read: a one-line error naming the device, exit status 2."""
    from rmvsnet.cli import main

    args = [str(tmp_path / a) if a.isupper() or a.endswith(".ply") else a for a in command]
    assert main([*args, "--device", "cuda"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "CUDA is not available" in err, err
