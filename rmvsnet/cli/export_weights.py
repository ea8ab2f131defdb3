"""``rmvsnet export-weights CKPT OUT.pt``: a Lightning checkpoint → a small tensors-only weights file."""

from __future__ import annotations

import argparse


def add_parser(subparsers) -> argparse.ArgumentParser:
    p = subparsers.add_parser(
        "export-weights",
        help="write the model weights of a Lightning checkpoint (rmvsnet fit) as a small .pt for --weights",
        description="Write the network weights of CKPT (float32 tensors, the shipped format) to OUT.pt. The "
        "checkpoint is read as --weights reads every file, without running code from it; a checkpoint that "
        "holds other Python objects needs --trust-pickle.",
    )
    p.add_argument("ckpt", metavar="CKPT", help="Lightning checkpoint (.ckpt) of rmvsnet fit")
    p.add_argument("out", metavar="OUT.pt", help="weights file to write (atomically)")
    p.add_argument("--note", default="", help="free text stored in the file's meta")
    p.add_argument("--trust-pickle", action="store_true",
                   help="unpickle CKPT fully, which runs any code it holds: only for a checkpoint you made")
    return p


def run(args: argparse.Namespace) -> int:
    from rmvsnet.weights import export_checkpoint

    print(export_checkpoint(args.ckpt, args.out, note=args.note, trust_pickle=args.trust_pickle))
    return 0
