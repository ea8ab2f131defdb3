"""Side by side with the 3D-CNN peer: ``rmvsnet depth --no-refine`` against MVSNet's full-volume 3D U-Net.

The issue's comparison, in one run on one machine: 3 views, D = 256, 1600×1200, the same thread count.

* ``peer``: MVSNet's regularizer (this project's ``cnn3d``: the 3D U-Net of the MVSNet paper on the full
  cost volume, then soft-argmin), random weights, one reference view through the model's own full-volume
  ``infer`` (what MVSNet-style code does), in a fresh process on random images (speed and memory do not
  depend on the pixels or the weights).
* ``rmvsnet depth --no-refine``: the command as a user runs it (defaults: backend ``auto``, the shipped GRU
  weights, streaming winner-take-all) on a generated scene of that size, one reference view, in a fresh
  process, reading the images and writing the depth, probability and picture files.
* the same command with ``--backend torch`` (the reference backend).

Each row is one fresh interpreter; "peak MB" is its ``VmHWM`` (peak resident set, interpreter and torch
included), read by the process itself at exit. Wall and CPU seconds are for the whole process (start-up,
loading, writing included for the CLI rows; the peer row times its ``infer`` call only, which favours the
peer).

Usage::

    python benchmarks/peer.py                                   # 1600x1200, 3 views, D=256, 2 threads
    python benchmarks/peer.py --size 640x512 --depth 128 --threads 1
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from memory import run_config  # noqa: E402

#: run inside the CLI rows' fresh interpreter: the CLI's main, then its own peak RSS and CPU time on stderr
_CLI_CHILD = (
    "import json, sys, time\n"
    "from rmvsnet.cli import main\n"
    "rc = main(sys.argv[1:])\n"
    "hwm = next(int(l.split()[1]) for l in open('/proc/self/status') if l.startswith('VmHWM:'))\n"
    "t = __import__('os').times()\n"
    "print('PEER ' + json.dumps({'rc': rc, 'peak_mb': hwm / 1024, 'cpu_seconds': t.user + t.system}),"
    " file=sys.stderr)\n"
    "sys.exit(rc)\n"
)


def run_cli(args: list[str], threads: int, timeout: float | None) -> dict:
    """``rmvsnet ARGS`` in a fresh interpreter; wall seconds measured here, peak and CPU by the child."""
    env = dict(os.environ, OMP_NUM_THREADS=str(threads), MKL_NUM_THREADS=str(threads))
    t0 = time.perf_counter()
    proc = subprocess.run([sys.executable, "-c", _CLI_CHILD, *args], capture_output=True, text=True,
                          timeout=timeout, env=env)
    wall = time.perf_counter() - t0
    report = [ln for ln in proc.stderr.splitlines() if ln.startswith("PEER ")]
    if proc.returncode != 0 or not report:
        tail = (proc.stderr.strip().splitlines() or ["?"])[-1]
        return {"error": f"rc {proc.returncode}: {tail[:80]}"}
    return {**json.loads(report[-1][5:]), "seconds": wall}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--size", default="1600x1200", help="WxH of every view")
    ap.add_argument("--views", type=int, default=3, help="views per reference, itself included")
    ap.add_argument("--depth", type=int, default=256, help="depth planes D")
    ap.add_argument("--threads", type=int, default=2, help="torch threads in every row")
    ap.add_argument("--scene", help="use this scene folder instead of generating one (needs >= --views views)")
    ap.add_argument("--rows", default="peer,cli,cli-torch", help="subset of peer,cli,cli-torch")
    ap.add_argument("--timeout", type=float, default=1800.0, help="seconds per row")
    ap.add_argument("--json", help="also write the rows to this JSON file")
    ap.add_argument("--direction", default="both", choices=["both", "forward"],
                    help="rmvsnet depth's --direction in the cli rows (default both, its default)")
    args = ap.parse_args(argv)
    W, H = (int(x) for x in args.size.lower().split("x"))
    rows = [r for r in args.rows.split(",") if r]

    with tempfile.TemporaryDirectory(prefix="rmvsnet_peer_") as tmp:
        scene = args.scene
        if scene is None and any(r.startswith("cli") for r in rows):
            scene = os.path.join(tmp, "scene")
            made = run_cli(["synth", scene, "--size", f"{W}x{H}", "--views", str(args.views), "--seed", "7",
                            "--num-depth", str(args.depth)], args.threads, args.timeout)
            if "error" in made:
                print(f"scene generation failed: {made['error']}", file=sys.stderr)
                return 1
        print(f"# {W}x{H}, {args.views} views, D = {args.depth}, {args.threads} thread(s) per row, one reference "
              f"view, fresh process per row; peak = VmHWM")
        header = f"{'row':<44} {'wall s':>8} {'cpu s':>8} {'peak MB':>9} {'peer / row (wall)':>18}"
        print(header)
        print("-" * len(header))
        results: dict[str, dict] = {}
        for row in rows:
            if row == "peer":
                label = "peer: MVSNet 3D U-Net, full volume (cnn3d)"
                res = run_config(dict(path="cnn3d", width=W, height=H, depth=args.depth, views=args.views,
                                      threads=args.threads, device="cpu", chunk=1), args.timeout)
            elif row in ("cli", "cli-torch"):
                extra = ["--backend", "torch"] if row == "cli-torch" else []
                label = "rmvsnet depth --no-refine" + (" --backend torch" if extra else " (defaults)")
                out = os.path.join(tmp, f"out_{row}")
                res = run_cli(["depth", scene, "-o", out, "--no-refine", "--threads", str(args.threads),
                               "--num-depth", str(args.depth), "--views", str(args.views), "--ref", "0",
                               "--direction", args.direction, *extra],
                              args.threads, args.timeout)
            else:
                ap.error(f"unknown row {row!r}")
            results[row] = res
            if "error" in res:
                print(f"{label:<44} {res['error']}", flush=True)
                continue
            ratio = ""
            if row != "peer" and "peer" in results and "error" not in results["peer"]:
                ratio = f"{results['peer']['seconds'] / res['seconds']:.2f}x"
            print(f"{label:<44} {res['seconds']:8.1f} {res['cpu_seconds']:8.1f} {res['peak_mb']:9.0f} {ratio:>18}",
                  flush=True)
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
