"""Export a Lightning checkpoint from ``rmvsnet fit`` to the small shipped weights format.

    python scripts/export_weights.py runs/synthetic_gru/checkpoints/last.ckpt rmvsnet/weights/rmvsnet_gru.pt
"""

from __future__ import annotations

import argparse

import torch

from rmvsnet.models import build_model
from rmvsnet.weights import load_state, save_weights


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("ckpt")
    p.add_argument("out")
    p.add_argument("--note", default="")
    a = p.parse_args()
    ck = torch.load(a.ckpt, map_location="cpu", weights_only=False)
    reg = ck.get("hyper_parameters", {}).get("regularizer", "gru")
    model = build_model(reg)
    model.load_state_dict(load_state(a.ckpt, reg))
    meta = {"global_step": ck.get("global_step"), "epoch": ck.get("epoch"), "source": a.ckpt, "note": a.note}
    save_weights(a.out, model, reg, meta)
    print(f"wrote {a.out} ({reg}, step {meta['global_step']})")


if __name__ == "__main__":
    main()
