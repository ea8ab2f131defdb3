"""Speed of the R-MVSNet entry points (in-process, warm, median of repeats).

Inference rows: every model variant through the depth engine (:func:`rmvsnet.inference.infer`, the
backend ``auto`` picks or ``--backend``; streaming where the model can, with ``chunk`` planes warped per
step) and the ConvGRU model's full-volume path (the model's ``infer(streaming=False)``).
Training rows: one forward + backward pass of the ConvGRU model over both sweep directions, stacked
in the batch (what the LightningModule does) versus two separate passes. Wall-clock and CPU seconds
(the process's CPU time, fairer on a shared machine). Random weights.

Usage::

    python benchmarks/speed.py                      # 320x256, D=64, 3 views
    python benchmarks/speed.py --size 640x512 --depth 128 --views 5 --models gru,zncc
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from collections.abc import Callable
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from memory import synthetic_rig  # noqa: E402

from rmvsnet.geometry import depth_hypotheses  # noqa: E402
from rmvsnet.inference import infer  # noqa: E402
from rmvsnet.models import build_model  # noqa: E402


def timed(fn: Callable[[], object], repeats: int) -> tuple[float, float]:
    """Median wall and CPU seconds of ``fn`` over ``repeats`` runs after one warm-up run."""
    fn()
    walls, cpus = [], []
    for _ in range(repeats):
        t0, c0 = time.perf_counter(), time.process_time()
        fn()
        walls.append(time.perf_counter() - t0)
        cpus.append(time.process_time() - c0)
    return statistics.median(walls), statistics.median(cpus)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--size", default="320x256", help="WxH")
    ap.add_argument("--depth", type=int, default=64)
    ap.add_argument("--views", type=int, default=3)
    ap.add_argument("--models", default="gru,spatial,wta,cnn3d,zncc")
    ap.add_argument("--chunks", default="1,8", help="streaming chunk sizes to time")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--backend", choices=("auto", "torch", "native"), default="auto", help="depth engine backend")
    ap.add_argument("--no-train", action="store_true", help="skip the training rows")
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    W, H = (int(x) for x in args.size.lower().split("x"))
    images, K, E = synthetic_rig(args.views, W, H)
    depths = depth_hypotheses(425.0, 935.0, args.depth).float()
    chunks = [int(c) for c in args.chunks.split(",")]
    print(f"# {W}x{H}, D={args.depth}, {args.views} views, {args.threads} thread(s), median of {args.repeats}")
    print(f"{'model':>8} {'path':>22} {'wall s':>8} {'cpu s':>8}")
    for name in args.models.split(","):
        torch.manual_seed(0)
        model = build_model(name).eval()
        streaming = name != "cnn3d"
        runs = ([(f"engine chunk={c}", dict(chunk=c, backend=args.backend)) for c in chunks] if streaming
                else [("infer full volume", {})])
        if name == "gru":
            runs.append(("infer full volume", dict(streaming=False)))

        def run(kw: dict, model=model):
            if "backend" in kw:
                return infer(model, images, K, E, depths, **kw)
            return model.infer(images, K, E, depths, **kw)

        for label, kw in runs:
            wall, cpu = timed(lambda kw=kw: run(kw), args.repeats)
            print(f"{name:>8} {label:>22} {wall:8.2f} {cpu:8.2f}", flush=True)
    if not args.no_train:
        torch.manual_seed(0)
        model = build_model("gru").train()
        target = torch.randint(0, args.depth, (1, H // 4, W // 4))

        def stacked():
            logits = model(images, K, E, depths, ("forward", "backward"))
            loss = sum(torch.nn.functional.cross_entropy(lg, target) for lg in logits)
            loss.backward()

        def separate():
            for d in ("forward", "backward"):
                logits = model(images, K, E, depths, (d,))
                torch.nn.functional.cross_entropy(logits[0], target).backward()

        for label, fn in (("train fwd+bwd stacked", stacked), ("train fwd+bwd separate", separate)):
            wall, cpu = timed(fn, args.repeats)
            print(f"{'gru':>8} {label:>22} {wall:8.2f} {cpu:8.2f}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
