"""Seconds per view of the variational depth refinement (paper §4.2: 6.2 s/view on a GTX 1080 Ti).

A reference view and 4 source views of a textured slanted plane (rendered analytically at the
depth-map size), a depth map half a plane step off, 20 iterations, float32, all torch threads (or
``--threads``). Prints a Markdown table of wall-clock and process CPU seconds (on a shared machine
the wall time includes waiting for the cores); a one-iteration warm-up per size is not timed.

    .venv/bin/python benchmarks/refinement.py [--sizes 160x128 320x256 800x600] [--repeats 2]
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np
import torch

from rmvsnet.geometry.refinement import RefinementConfig, refine_depth


def _look_at(center, target, up=(0.0, -1.0, 0.0)) -> np.ndarray:
    c = np.asarray(center, dtype=np.float64)
    z = np.asarray(target, dtype=np.float64) - c
    z /= np.linalg.norm(z)
    x = np.cross(np.asarray(up), z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    E = np.eye(4)
    E[:3, :3] = np.stack([x, y, z])
    E[:3, 3] = -E[:3, :3] @ c
    return E


def make_views(width: int, height: int, num_sources: int = 4, seed: int = 0) -> dict[str, torch.Tensor]:
    """A textured plane seen by a reference and ``num_sources`` cameras (float32 tensors, B = 1)."""
    rng = np.random.default_rng(seed)
    f = 1.2 * width
    K = np.array([[f, 0, (width - 1) / 2], [0, f, (height - 1) / 2], [0, 0, 1.0]])
    target = np.array([0.0, 0.0, 4.0])
    Es = [_look_at([0, 0, 0], target)]
    for i in range(num_sources):
        a = 2 * np.pi * i / num_sources
        Es.append(_look_at([0.4 * np.cos(a), 0.4 * np.sin(a), 0.0], target))
    n = np.array([0.3, -0.2, -1.0])
    n /= np.linalg.norm(n)
    c = n @ target
    ax = np.cross(n, [0.0, 1.0, 0.0])
    ax /= np.linalg.norm(ax)
    bx = np.cross(n, ax)
    freq = rng.normal(size=(8, 2)) * width / 40.0  # texture detail scales with the image
    phase = rng.uniform(0, 2 * np.pi, (8, 3))
    images, depth = [], None
    u, v = np.meshgrid(np.arange(width), np.arange(height))
    pix = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(K).T
    for k, E in enumerate(Es):
        R, t = E[:3, :3], E[:3, 3]
        C = -R.T @ t
        rays = pix @ R
        s = (c - n @ C) / (rays @ n)
        X = C + s[..., None] * rays
        st = np.stack([X @ ax, X @ bx], -1)
        images.append((0.5 + 0.2 * np.sin(2 * np.pi * (st @ freq.T)[..., None] + phase).sum(-2) / 2).clip(0, 1))
        if k == 0:
            depth = s
    T = lambda a: torch.from_numpy(np.ascontiguousarray(a)).float()  # noqa: E731
    img = torch.stack([T(im).permute(2, 0, 1) for im in images])[None]
    return dict(ref=img[:, 0], src=img[:, 1:], depth=T(depth)[None], K=T(K)[None],
                E=T(Es[0])[None], Ks=T(K)[None, None].repeat(1, num_sources, 1, 1),
                Es=torch.stack([T(E) for E in Es[1:]])[None])


def time_refinement(width: int, height: int, repeats: int, iterations: int = 20) -> tuple[float, float]:
    """(wall seconds, process CPU seconds over all threads) of the fastest of ``repeats`` runs."""
    v = make_views(width, height)
    step = 0.02  # relative depth of one plane step
    init = v["depth"] * (1 + 0.5 * step)
    args = (init, v["ref"], v["src"], v["K"], v["E"], v["Ks"], v["Es"], step * init)
    cfg = RefinementConfig(iterations=iterations)
    refine_depth(*args, config=RefinementConfig(iterations=1))  # warm-up
    times = []
    for _ in range(repeats):
        t, c = time.perf_counter(), time.process_time()
        refine_depth(*args, config=cfg)
        times.append((time.perf_counter() - t, time.process_time() - c))
    return min(times)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--sizes", nargs="+", default=["160x128", "320x256", "800x600"], help="depth-map sizes WxH")
    p.add_argument("--repeats", type=int, default=2, help="timed runs per size (the minimum is reported)")
    p.add_argument("--threads", type=int, default=0, help="torch threads (0: all cores)")
    a = p.parse_args(argv)
    torch.set_num_threads(a.threads or os.cpu_count() or 1)
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, {os.cpu_count()} cores, "
          f"load average {load:.1f} at start; 4 source views, 20 iterations, float32")
    print()
    print("| depth map | s / view (wall) | CPU s / view (all threads) |")
    print("|---|---|---|")
    for size in a.sizes:
        w, h = (int(x) for x in size.lower().split("x"))
        wall, cpu = time_refinement(w, h, a.repeats)
        print(f"| {w}×{h} | {wall:.2f} | {cpu:.2f} |", flush=True)
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(f"\nload average {load:.1f} at the end (paper: 6.2 s/view on a GTX 1080 Ti)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
