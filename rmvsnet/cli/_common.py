"""Arguments shared by ``depth``, ``reconstruct`` and ``demo``, and the help formatter of every subcommand."""

from __future__ import annotations

import argparse
import copy

from rmvsnet.errors import InputError

REGULARIZERS = ("gru", "cnn3d", "spatial", "wta", "zncc")


_NO_HELP = "\x00"  # stands for a missing help text (argparse skips blank ones) that still shows a default


class HelpFormatter(argparse.HelpFormatter):
    """The ``--help`` of every subcommand: each option that has a default shows it once, as ``(default: X)``
    at the end of its help (``on``/``off`` for ``--x/--no-x`` switches). Options without a default (None)
    and plain flags show none; their help says what happens when they are left out.

    Example:
        >>> p = argparse.ArgumentParser(prog="x", formatter_class=HelpFormatter)
        >>> _ = p.add_argument("--views", type=int, default=5, help="views per reference")
        >>> _ = p.add_argument("--seed", type=int, default=7)
        >>> _ = p.add_argument("--refine", action=argparse.BooleanOptionalAction, default=True, help="refinement")
        >>> _ = p.add_argument("--json", action="store_true", help="print JSON")
        >>> text = " ".join(p.format_help().split())
        >>> _ = p.add_argument("--upsample", type=int, default=2, help="upsampling (paper: 2)")
        >>> "views per reference (default: 5)" in text, "--seed SEED (default: 7)" in text
        (True, True)
        >>> "upsampling (paper: 2; default: 2)" in " ".join(p.format_help().split())
        True
        >>> "refinement (default: on)" in text, "print JSON (default" in text
        (True, False)
    """

    def _format_action(self, action: argparse.Action) -> str:
        if not action.help and default_text(action) is not None:  # an option with a default but no help
            action = copy.copy(action)
            action.help = _NO_HELP
        return super()._format_action(action)

    def _get_help_string(self, action: argparse.Action) -> str:
        # Python's BooleanOptionalAction appends its own "(default: %(default)s)" in some versions
        text = "" if action.help == _NO_HELP else (action.help or "").replace(" (default: %(default)s)", "").strip()
        shown = default_text(action)
        if shown is None or "%(default)" in text:
            return text
        shown = shown.replace("%", "%%")
        if text.endswith(")") and "(" in text:  # "views (paper: 3)" -> "views (paper: 3; default: 5)"
            return f"{text[:-1]}; default: {shown})"
        return f"{text} (default: {shown})".lstrip()


def default_text(action: argparse.Action) -> str | None:
    """How ``--help`` shows the default of ``action``, or None when it shows none."""
    default = action.default
    if default is None or default is argparse.SUPPRESS:
        return None
    if isinstance(action, argparse.BooleanOptionalAction):
        return "on" if default else "off"
    if action.nargs == 0:  # store_true / store_false / store_const / count flags
        return None
    if not action.option_strings and action.nargs not in ("?", "*"):  # a required positional argument
        return None
    if isinstance(default, list | tuple):
        return " ".join(str(v) for v in default)
    return str(default)


def positive_int(s: str) -> int:
    try:
        v = int(s)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {s!r}") from None
    if v <= 0:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {v}")
    return v


def positive_float(s: str) -> float:
    try:
        v = float(s)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive number, got {s!r}") from None
    if not v > 0 or v == float("inf"):
        raise argparse.ArgumentTypeError(f"expected a positive number, got {s}")
    return v


def add_depth_arguments(p: argparse.ArgumentParser, upsample: int = 1) -> None:
    p.add_argument("--views", type=positive_int, default=5, help="views per reference incl. itself")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--num-depth", type=positive_int, help="depth planes D (default: the cam file's, else --auto-depth)")
    g.add_argument("--auto-depth", action="store_true", help="D from the image resolution (paper supplementary)")
    p.add_argument("--uniform-depth", action="store_true", help="uniform instead of inverse-depth hypotheses")
    p.add_argument("--regularizer", choices=REGULARIZERS, default="gru", help="cost regularizer")
    p.add_argument("--weights", help="weights file (.pt or Lightning .ckpt), or 'authors-dtu' (the R-MVSNet "
                   "authors' DTU-trained network, shipped); default: the shipped ones of --regularizer")
    p.add_argument("--refine", action=argparse.BooleanOptionalAction, default=True,
                   help="variational depth refinement")
    p.add_argument("--upsample", type=positive_int, default=upsample,
                   help="upsample depth before refinement (paper T&T: 2)")
    p.add_argument("--scale", type=float, default=1.0, help="resize input images by this factor first")
    p.add_argument("--chunk", type=positive_int, default=4, help="depth planes per streaming step")
    p.add_argument("--max-memory", type=positive_float, metavar="GB",
                   help="memory budget of the network's inference: sweep the image in overlapping tiles sized "
                        "to fit (gru, spatial, wta; any image size)")
    p.add_argument("--tile", type=positive_int, metavar="PX", help="tile side in image pixels (overrides --max-memory)")
    p.add_argument("--threads", type=positive_int, help="torch CPU threads")


def depth_options(args: argparse.Namespace):
    from rmvsnet.pipeline.depth import DepthOptions
    from rmvsnet.pipeline.refine import RefinementConfig

    if not args.scale > 0:
        raise InputError(f"--scale must be > 0, got {args.scale}")
    if args.views < 2:
        raise InputError(f"--views must be at least 2 (reference + one source), got {args.views}")
    if args.threads:
        import torch

        torch.set_num_threads(args.threads)
    return DepthOptions(
        num_views=args.views,
        num_depth=args.num_depth,
        auto_depth=args.auto_depth,
        inverse_depth=not args.uniform_depth,
        chunk=args.chunk,
        scale=args.scale,
        refine=args.refine,
        refinement=RefinementConfig(upsample=args.upsample),
        max_memory_gb=args.max_memory,
        tile=args.tile,
    )


def load_model(regularizer: str, weights: str | None):
    from rmvsnet.weights import load_weights_option

    return load_weights_option(regularizer, weights)
