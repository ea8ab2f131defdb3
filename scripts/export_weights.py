"""Export a Lightning checkpoint from ``rmvsnet fit`` to the small shipped weights format (the same as
``rmvsnet export-weights CKPT OUT.pt``; the checkpoint is read without running code from it).

    python scripts/export_weights.py runs/synthetic_gru/checkpoints/last.ckpt rmvsnet/weights/rmvsnet_gru.pt
"""

from __future__ import annotations

import sys

from rmvsnet.cli import main

if __name__ == "__main__":
    sys.exit(main(["export-weights", *sys.argv[1:]]))
