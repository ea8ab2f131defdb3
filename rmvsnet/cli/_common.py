"""Arguments shared by ``depth``, ``reconstruct`` and ``demo``, and the help formatter of every subcommand."""

from __future__ import annotations

import argparse
import copy
import math

from rmvsnet.errors import InputError

REGULARIZERS = ("gru", "cnn3d", "cnn3d-window", "spatial", "wta", "zncc")


_NO_HELP = "\x00"  # stands for a missing help text (argparse skips blank ones) that still shows a default


class HelpFormatter(argparse.HelpFormatter):
    """The ``--help`` of every subcommand: each option that has a default shows it once, as ``(default: X)``
    at the end of its help (``on``/``off`` for ``--x/--no-x`` switches). Options without a default (None)
    and plain flags show none; their help says what happens when they are left out. A numeric option's
    range (its :class:`NumberRange` type) comes first: ``(range: (0, 64]; default: 1.0)``.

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
        >>> _ = p.add_argument("--prob", type=unit_interval, default=0.3, help="min probability (paper: 0.3)")
        >>> "min probability (paper: 0.3; range: [0, 1]; default: 0.3)" in " ".join(p.format_help().split())
        True
    """

    def _format_action(self, action: argparse.Action) -> str:
        if not action.help and (default_text(action) is not None or range_text(action) is not None):
            action = copy.copy(action)  # an option with a default or range but no help
            action.help = _NO_HELP
        return super()._format_action(action)

    def _get_help_string(self, action: argparse.Action) -> str:
        # Python's BooleanOptionalAction appends its own "(default: %(default)s)" in some versions
        text = "" if action.help == _NO_HELP else (action.help or "").replace(" (default: %(default)s)", "").strip()
        extras = []
        if (rng := range_text(action)) is not None:
            extras.append(f"range: {rng}")
        shown = default_text(action)
        if shown is not None and "%(default)" not in text:
            extras.append(f"default: {shown}")
        if not extras:
            return text
        extra = "; ".join(extras).replace("%", "%%")
        if text.endswith(")") and "(" in text:  # "views (paper: 3)" -> "views (paper: 3; default: 5)"
            return f"{text[:-1]}; {extra})"
        return f"{text} ({extra})".lstrip()


class ArgumentParser(argparse.ArgumentParser):
    """The parser of ``rmvsnet`` and its subcommands: a usage error is one line on stderr,
    ``rmvsnet: error: <command>: <what is wrong>; see rmvsnet <command> --help``, and exit code 2 (argparse's
    ``error`` prints the whole usage first).

    Example:
        >>> import contextlib, io
        >>> p = ArgumentParser(prog="x")
        >>> _ = p.add_argument("--scale", type=float_range(0, 64, lo_open=True))
        >>> err = io.StringIO()
        >>> with contextlib.redirect_stderr(err):
        ...     try:
        ...         p.parse_args(["--scale", "inf"])
        ...     except SystemExit as e:
        ...         print(e.code)
        2
        >>> print(err.getvalue().strip())
        rmvsnet: error: x: argument --scale: expected a finite number in (0, 64], got 'inf'; see x --help
    """

    def error(self, message: str):  # type: ignore[override]
        line = " ".join(str(message).split())
        command = self.prog.removeprefix("rmvsnet").strip()  # "rmvsnet depth" -> "depth"
        self.exit(2, f"rmvsnet: error: {command + ': ' if command else ''}{line}; see {self.prog} --help\n")


def range_text(action: argparse.Action) -> str | None:
    """How ``--help`` shows the range of ``action``'s values (a :class:`NumberRange` / :class:`NumberList`
    type), or None."""
    describe = getattr(action.type, "describe", None)
    return describe() if callable(describe) else None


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


class NumberRange:
    """An argparse ``type=``: a finite number (an integer with ``integer=True``) inside a range; anything
    else (text, nan, ±inf, out of range) is a usage error naming the range. ``--help`` shows the range
    (:class:`HelpFormatter`: ``(range: ...; default: ...)``).

    Args:
        lo, hi: the bounds (None: unbounded on that side). lo_open, hi_open: exclude the bound itself.
        integer: only whole numbers (written without a fraction or exponent).

    Example:
        >>> unit = NumberRange(0, 1)
        >>> unit("0.3"), unit.describe()
        (0.3, '[0, 1]')
        >>> unit("nan")
        Traceback (most recent call last):
        argparse.ArgumentTypeError: expected a finite number in [0, 1], got 'nan'
        >>> views = NumberRange(2, 1024, integer=True)
        >>> views("5"), views.describe()
        (5, 'integers 2..1024')
        >>> NumberRange(0, lo_open=True).describe()
        '> 0'
    """

    def __init__(self, lo: float | None = None, hi: float | None = None, *, lo_open: bool = False,
                 hi_open: bool = False, integer: bool = False):
        self.lo, self.hi, self.lo_open, self.hi_open, self.integer = lo, hi, lo_open, hi_open, integer
        self.__name__ = "integer" if integer else "number"  # argparse names the type in some messages

    def contains(self, v: float) -> bool:
        """Whether ``v`` (already a number) lies in the range."""
        if not math.isfinite(v) or (self.integer and v != int(v)):
            return False
        if self.lo is not None and (v < self.lo or (self.lo_open and v == self.lo)):
            return False
        return not (self.hi is not None and (v > self.hi or (self.hi_open and v == self.hi)))

    def describe(self) -> str:
        """The range as ``--help`` shows it: ``[0, 1]``, ``(0, 64]``, ``> 0``, ``integers 2..4096``, ``integers >= 1``
        (integer bounds are closed)."""
        fmt = lambda v: f"{v:g}" if isinstance(v, float) else str(v)  # noqa: E731
        lo, hi = self.lo, self.hi
        if self.integer:  # integer bounds are closed: an open one is the next integer
            lo = None if lo is None else (math.floor(lo) + 1 if self.lo_open else math.ceil(lo))
            hi = None if hi is None else (math.ceil(hi) - 1 if self.hi_open else math.floor(hi))
            if lo is not None and hi is not None:
                return f"integers {lo}..{hi}"
            return "integers" + ("" if lo is None and hi is None else f" >= {lo}" if hi is None else f" <= {hi}")
        if lo is not None and hi is not None:
            return f"{'(' if self.lo_open else '['}{fmt(lo)}, {fmt(hi)}{')' if self.hi_open else ']'}"
        if lo is not None:
            return f"{'>' if self.lo_open else '>='} {fmt(lo)}"
        if hi is not None:
            return f"{'<' if self.hi_open else '<='} {fmt(hi)}"
        return "finite numbers"

    def __call__(self, s: str) -> int | float:
        what = self.describe().replace("integers", "an integer") if self.integer else \
            f"a finite number in {self.describe()}" if self.lo is not None and self.hi is not None else \
            f"a finite number {self.describe()}"
        try:
            v: int | float = int(s) if self.integer else float(s)
        except (TypeError, ValueError):
            raise argparse.ArgumentTypeError(f"expected {what}, got {s!r}") from None
        if not self.contains(v):
            raise argparse.ArgumentTypeError(f"expected {what}, got {s!r}")
        return v

    def __repr__(self) -> str:
        return f"NumberRange({self.describe()})"


class NumberList:
    """An argparse ``type=``: comma-separated numbers, each in ``element``'s range (at least one).

    Example:
        >>> NumberList(NumberRange(0, lo_open=True))("0.01, 0.05")
        (0.01, 0.05)
    """

    def __init__(self, element: NumberRange):
        self.element = element
        self.__name__ = "list"

    def describe(self) -> str:
        return f"comma-separated, each {self.element.describe()}"

    def __call__(self, s: str) -> tuple:
        parts = [x for x in str(s).split(",") if x.strip()]
        if not parts:
            raise argparse.ArgumentTypeError(f"expected comma-separated numbers {self.element.describe()}, got {s!r}")
        try:
            return tuple(self.element(x.strip()) for x in parts)
        except argparse.ArgumentTypeError:
            raise argparse.ArgumentTypeError(
                f"expected comma-separated numbers, each {self.element.describe()}, got {s!r}") from None


def int_range(lo: int | None = None, hi: int | None = None) -> NumberRange:
    """Integers in ``lo..hi`` (both included; None: unbounded)."""
    return NumberRange(lo, hi, integer=True)


def float_range(lo: float | None = None, hi: float | None = None, *, lo_open: bool = False,
                hi_open: bool = False) -> NumberRange:
    """Finite numbers between ``lo`` and ``hi`` (closed unless ``lo_open`` / ``hi_open``)."""
    return NumberRange(lo, hi, lo_open=lo_open, hi_open=hi_open)


#: the limit on depth planes D (``rmvsnet.pipeline.depth.DepthOptions.max_num_depth``: time grows with D)
MAX_NUM_DEPTH = 4096
#: view ids (pair.txt)
VIEW_ID = int_range(0, 2**31 - 1)
#: seeds as numpy and COLMAP take them
SEED = int_range(0, 2**32 - 1)
positive_int = int_range(1)
#: finite numbers > 0
positive_float = float_range(0, lo_open=True)
#: probabilities and fractions: [0, 1]
unit_interval = float_range(0, 1)
num_depth_type = int_range(2, MAX_NUM_DEPTH)
#: --scale: an image resize factor (what fits in memory is checked once the image sizes are known)
scale_type = float_range(0, 64, lo_open=True)
#: views per sample (memory grows with them; checked against the memory once the image sizes are known)
MAX_VIEWS = 1024
#: the refinement's depth upsampling (paper: 2 on Tanks and Temples)
MAX_UPSAMPLE = 16


def add_depth_arguments(p: argparse.ArgumentParser, upsample: int = 1) -> None:
    p.add_argument("--views", type=int_range(2, MAX_VIEWS), default=5, help="views per reference incl. itself")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--num-depth", type=num_depth_type,
                   help="depth planes D (default: the cam file's, else --auto-depth)")
    g.add_argument("--auto-depth", action="store_true", help="D from the image resolution (paper supplementary)")
    p.add_argument("--uniform-depth", action="store_true", help="uniform instead of inverse-depth hypotheses")
    p.add_argument("--regularizer", choices=REGULARIZERS, default="gru", help="cost regularizer")
    p.add_argument("--weights", help="weights file (.pt or Lightning .ckpt), or 'authors-dtu' (the R-MVSNet "
                   "authors' DTU-trained network, shipped) or 'authors-synthetic' (that network fine-tuned on "
                   "generated scenes, shipped); default: the shipped ones of --regularizer")
    p.add_argument("--refine", action=argparse.BooleanOptionalAction, default=True,
                   help="variational depth refinement")
    p.add_argument("--upsample", type=int_range(1, MAX_UPSAMPLE), default=upsample,
                   help="upsample depth before refinement (paper T&T: 2)")
    p.add_argument("--scale", type=scale_type, default=1.0,
                   help="resize input images by this factor first (checked against the memory first)")
    p.add_argument("--chunk", type=int_range(1, MAX_NUM_DEPTH), default=4,
                   help="depth planes per streaming step (at most D are used)")
    p.add_argument("--max-memory", type=float_range(0, 1e6, lo_open=True), metavar="GB",
                   help="memory budget of the network's inference: sweep the image in overlapping tiles sized "
                        "to fit (gru, spatial, wta; any image size)")
    p.add_argument("--tile", type=int_range(4, 1 << 20), metavar="PX",
                   help="tile side in image pixels (overrides --max-memory)")
    p.add_argument("--threads", type=int_range(1, 1024), help="torch CPU threads")


def depth_options(args: argparse.Namespace):
    from rmvsnet.pipeline.depth import DepthOptions
    from rmvsnet.pipeline.refine import RefinementConfig

    if not (args.scale > 0 and math.isfinite(args.scale)):
        raise InputError(f"--scale must be a finite number > 0, got {args.scale}")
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
