"""``--backend``, ``--direction``, ``--subplane`` and ``--device``: the depth engine's options on ``depth``,
``reconstruct``, ``demo`` (all four) and ``evaluate`` (``--device``)."""

from __future__ import annotations

import argparse

from rmvsnet.cli._common import int_range


def add_engine_arguments(p: argparse.ArgumentParser, backend: bool = True) -> None:
    """Add ``--device`` (and ``--backend``) to a subcommand's parser (``backend=False``: evaluate, whose
    distances run on the CPU whatever the device)."""
    where = "where torch runs" if backend else "device check (the distances themselves run on the CPU)"
    p.add_argument("--device", choices=("auto", "cpu", "cuda"), default="auto",
                   help=f"{where}: auto = CUDA when available, else the CPU; cuda without CUDA is an error")
    if backend:
        p.add_argument("--backend", choices=("auto", "torch", "native"), default="auto",
                       help="depth engine backend: torch (the reference, any device), native (CPU kernels) or "
                            "auto (the faster on this CPU, measured once and cached)")
        # the engine's DEFAULT_DIRECTION (a literal here: --help must not import torch; a test ties the two)
        p.add_argument("--direction", choices=("both", "forward", "backward"), default="both",
                       help="depth sweep of the GRU: both (each plane scored by the mean of the forward and "
                            "backward sweeps; twice the sweep time, D score maps per tile kept) or one sweep "
                            "(memory independent of D)")
        # the engine's DEFAULT_SUBPLANE (a literal, as above; a test ties the two)
        p.add_argument("--subplane", type=int_range(0, 64), default=3, metavar="K",
                       help="depth between planes: the softmax-weighted mean plane index over the winner +- K "
                            "planes; 0 = the winning plane's depth")


def engine_device(args: argparse.Namespace):
    """The torch device ``--device`` names (a one-line InputError for ``cuda`` without CUDA)."""
    from rmvsnet.inference import resolve_device

    return resolve_device(args.device)


def apply_engine_options(args: argparse.Namespace, opts) -> None:
    """Copy ``--backend`` / ``--direction`` / ``--subplane`` / ``--device`` into a
    :class:`~rmvsnet.pipeline.depth.DepthOptions`."""
    opts.device = args.device
    opts.backend = args.backend
    opts.direction = args.direction
    opts.subplane = args.subplane
