"""The memory model of every regularizer against the measured peak: what ``rmvsnet depth``'s pre-check
estimates (:func:`rmvsnet.inference.estimate_model_memory_bytes`) and what the inference really takes.

Each row runs :func:`rmvsnet.inference.infer` (torch backend, one thread, float32, CPU, the shipped weights)
in a FRESH Python subprocess on random images of a small rig: a warm-up at 32×32 first (the allocator's and
oneDNN's first buffers), then the resident set size is read ("base"), the inputs are made and the model runs
once; "measured" is the peak RSS (``VmHWM``; not ``ru_maxrss``, which Linux carries over from the parent
process through exec) − base, the inputs included, as in the estimate. The
pre-check refuses a run when the estimate exceeds 90 % of the available memory, so the estimate should not be
below the measured peak; repeated runs of a row measure up to ~30 % apart on the shared test machine, and
``tests/robustness/test_memory_model.py`` runs the same rows and asserts 0.8 × measured ≤ estimate ≤
3 × measured.

Usage::

    python benchmarks/memory_model.py                 # the table, one row per model (default sizes)
    python benchmarks/memory_model.py --raw           # NAME MEASURED ESTIMATE in bytes (the test's)
    python benchmarks/memory_model.py --one cnn3d --size 256x320 --views 3 --depth 128
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys

#: (H, W, N, D, chunk) per model: sizes whose working set (~100-300 MB) stands well above the noise
SIZES = {
    "gru": (768, 1024, 3, 16, 4),
    "spatial": (768, 1024, 3, 16, 4),
    "wta": (768, 1024, 3, 16, 4),
    "cnn3d": (256, 320, 3, 64, 4),
    "cnn3d-window": (256, 320, 3, 160, 4),
    "zncc": (1024, 1280, 3, 16, 8),
    "authors-dtu": (512, 640, 3, 16, 4),
}

_CHILD = r"""
import resource, sys, torch
torch.set_num_threads(1)
from rmvsnet.inference import EngineOptions, estimate_model_memory_bytes, infer
from rmvsnet.weights import load_weights_option
name, H, W, N, D, chunk = sys.argv[1], *map(int, sys.argv[2:])
model = load_weights_option("gru", "authors-dtu") if name == "authors-dtu" else load_weights_option(name)
def inputs(H, W, D):
    images = torch.rand(1, N, 3, H, W)
    K = torch.tensor([[W * 0.8, 0, (W - 1) / 2], [0, W * 0.8, (H - 1) / 2], [0, 0, 1]]).expand(1, N, 3, 3).clone()
    E = torch.eye(4).repeat(1, N, 1, 1)
    E[0, :, 0, 3] = 0.1 * torch.arange(N)
    return images, K, E, torch.linspace(2.0, 4.0, D)[None]
opts = EngineOptions(backend="torch", chunk=chunk)
rss = lambda: int(open("/proc/self/statm").read().split()[1]) * resource.getpagesize()
# the peak of this process's own memory (VmHWM): ru_maxrss would carry over the parent's peak through exec
hwm = lambda: next(int(ln.split()[1]) * 1024 for ln in open("/proc/self/status") if ln.startswith("VmHWM:"))
with torch.no_grad():
    infer(model, *inputs(32, 32, 4), opts)  # warm-up: the allocator's and oneDNN's first buffers
    base = rss()
    infer(model, *inputs(H, W, D), opts)
print(name, hwm() - base,
      estimate_model_memory_bytes(model, H, W, N, D, chunk))
"""


def measure(rows: dict[str, tuple[int, int, int, int, int]], timeout: float = 600) -> dict[str, tuple[int, int]]:
    """name -> (measured peak − base, estimate) in bytes for each row (H, W, N, D, chunk), each row in a fresh
    process (one process for all rows measured less reproducibly: what earlier rows leave in the heap)."""
    env = dict(os.environ, OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")
    out = {}
    for name, row in rows.items():
        r = subprocess.run([sys.executable, "-c", _CHILD, name, *map(str, row)], capture_output=True, text=True,
                           timeout=timeout, env=env)
        if r.returncode != 0:
            raise RuntimeError(f"{name}: {r.stderr[-2000:]}")
        _, measured, estimate = r.stdout.split()[-3:]
        out[name] = (int(measured), int(estimate))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--one", choices=tuple(SIZES), help="one model (default: every model)")
    ap.add_argument("--size", help="HxW (default: the model's row)")
    ap.add_argument("--views", type=int)
    ap.add_argument("--depth", type=int)
    ap.add_argument("--chunk", type=int)
    ap.add_argument("--raw", action="store_true", help="print NAME MEASURED ESTIMATE (bytes) per row")
    args = ap.parse_args()
    rows = {}
    for name in [args.one] if args.one else list(SIZES):
        H, W, N, D, chunk = SIZES[name]
        if args.size:
            H, W = (int(x) for x in args.size.lower().split("x"))
        rows[name] = (H, W, args.views or N, args.depth or D, args.chunk or chunk)
    result = measure(rows)
    if args.raw:
        for name, (m, e) in result.items():
            print(name, m, e)
        return
    print("| model | size | N | D | chunk | measured MiB | estimate MiB | estimate / measured |")
    print("|---|---|---|---|---|---|---|---|")
    for name, (m, e) in result.items():
        H, W, N, D, chunk = rows[name]
        print(f"| {name} | {W}x{H} | {N} | {D} | {chunk} | {m / 2**20:.0f} | {e / 2**20:.0f} | {e / m:.2f} |")


if __name__ == "__main__":
    main()
