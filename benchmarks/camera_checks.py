"""Cost of the camera value checks that ``Scene.validate`` runs once per scene before any compute
(:func:`rmvsnet.data.scene.check_camera_values`: float32 range, field of view, parallax of every view
against its sources), on rings of N cameras (640×512, 10 sources each), built in memory (no files).

    python benchmarks/camera_checks.py --views 49,500,2000 --repeat 5
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

import numpy as np

from rmvsnet.data.io import CamFile
from rmvsnet.data.scene import Scene, View, check_camera_values
from rmvsnet.data.synthetic.scenes import look_at


def ring_scene(n: int, sources: int = 10, size: tuple[int, int] = (640, 512)) -> tuple[Scene, dict]:
    W, H = size
    K = np.array([[0.8 * W, 0, (W - 1) / 2], [0, 0.8 * W, (H - 1) / 2], [0, 0, 1.0]])
    views = {}
    for i in range(n):
        a = 2 * np.pi * i / n
        E = look_at(np.array([5 * np.cos(a), 5 * np.sin(a), 0.5 * np.sin(3 * a)]), np.zeros(3))
        srcs = [((i + k) % n, 1.0) for k in range(1, sources + 1) if (i + k) % n != i]
        views[i] = View(i, Path(f"images/{i:08d}.png"), Path(f"cams/{i:08d}_cam.txt"),
                        CamFile(E, K, 3.0, depth_max=7.0), srcs)
    return Scene("ring", views), {i: size for i in range(n)}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--views", default="49,500,2000", help="comma list of scene sizes N")
    p.add_argument("--sources", type=int, default=10)
    p.add_argument("--repeat", type=int, default=5)
    a = p.parse_args()
    print(f"# check_camera_values, {a.sources} sources per view, median of {a.repeat}; "
          f"{os.cpu_count()} CPUs, load {os.getloadavg()[0]:.1f}")
    print("| views | pairs | ms | ms per view |")
    print("|---:|---:|---:|---:|")
    for n in (int(v) for v in a.views.split(",")):
        scene, sizes = ring_scene(n, a.sources)
        check_camera_values(scene, sizes)  # warm-up
        ts = []
        for _ in range(a.repeat):
            t = time.perf_counter()
            check_camera_values(scene, sizes)
            ts.append(time.perf_counter() - t)
        ms = 1e3 * float(np.median(ts))
        pairs = sum(len(v.sources) for v in scene.views.values())
        print(f"| {n} | {pairs} | {ms:.1f} | {ms / n:.3f} |")


if __name__ == "__main__":
    main()
