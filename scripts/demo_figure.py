"""Compose the README picture from a demo run: reference image, initial depth, refined depth,
probability and the fused cloud's rendering, side by side at one height.

    rmvsnet demo -o demo_out && python scripts/demo_figure.py demo_out docs/demo.png
"""

from __future__ import annotations

import argparse
from pathlib import Path

from PIL import Image


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("demo_dir")
    p.add_argument("out")
    p.add_argument("--view", type=int, default=0)
    p.add_argument("--height", type=int, default=256)
    a = p.parse_args()
    d = Path(a.demo_dir)
    v = f"{a.view:08d}"
    paths = [d / "scene" / "images" / f"{v}.png", d / "reconstruction" / "depths" / f"{v}_init.png",
             d / "reconstruction" / "depths" / f"{v}_refined.png", d / "reconstruction" / "depths" / f"{v}_prob.png",
             d / "reconstruction" / "fused.png"]
    tiles = []
    for path in paths:
        im = Image.open(path).convert("RGB")
        tiles.append(im.resize((round(im.width * a.height / im.height), a.height), Image.NEAREST))
    gap = 4
    canvas = Image.new("RGB", (sum(t.width for t in tiles) + gap * (len(tiles) - 1), a.height), "white")
    x = 0
    for t in tiles:
        canvas.paste(t, (x, 0))
        x += t.width + gap
    canvas.save(a.out)
    print(f"wrote {a.out} ({canvas.width}x{canvas.height})")


if __name__ == "__main__":
    main()
