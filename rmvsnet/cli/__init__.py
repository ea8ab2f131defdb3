"""The ``rmvsnet`` command. It only parses and calls: each subcommand lives in its own module
(``rmvsnet/cli/<name>.py``) exposing ``add_parser(subparsers)`` and ``run(args) -> int``.

User errors become one line on stderr, ``rmvsnet: error: <file>: <what is wrong; what was
expected>``, and exit code 2; ``--debug`` (anywhere on the command line) shows the traceback instead.
User errors are: :class:`rmvsnet.errors.InputError`; files that are missing, not readable or
writable, or directories (``FileNotFoundError``, ``PermissionError``, ``IsADirectoryError``,
``NotADirectoryError``); a full disk or read-only file system; running out of memory (the message
names the options that shrink the run: ``--scale``, ``--chunk``, ``--views``); argparse usage errors
(a bad option value names the option and its range, also on one line) and jsonargparse/LightningCLI usage
errors. Everything else is an internal bug and keeps its traceback.
Ctrl-C exits with 130 after one line (completed outputs are kept; a re-run resumes).
A :class:`rmvsnet.errors.RunNotice` (a run that succeeds but deserves a look) is one line on stderr,
``rmvsnet: warning: <message>``.
"""

from __future__ import annotations

import argparse
import errno
import functools
import importlib
import importlib.metadata
import os
import sys
import warnings
from collections.abc import Callable

from rmvsnet.cli._common import ArgumentParser, HelpFormatter
from rmvsnet.configs import available as available_configs
from rmvsnet.errors import InputError, RunNotice, is_out_of_memory, memory_error_message

# subcommand -> module; the Lightning subcommands are handed to LightningCLI untouched.
COMMANDS = {
    "synth": "rmvsnet.cli.synth",
    "depth": "rmvsnet.cli.depth",
    "reconstruct": "rmvsnet.cli.reconstruct",
    "evaluate": "rmvsnet.cli.evaluate",
    "demo": "rmvsnet.cli.demo",
    "colmap": "rmvsnet.cli.colmap",
    "sfm": "rmvsnet.cli.sfm",
    "export-colmap": "rmvsnet.cli.export_colmap",
    "export-weights": "rmvsnet.cli.export_weights",
}
LIGHTNING_COMMANDS = ("fit", "validate", "test", "predict")
EXIT_USER_ERROR = 2
#: the optional dependencies (top-level module -> the extra that installs it): a command that needs a
#: missing one says which ``pip install 'rmvsnet[EXTRA]'`` adds it
EXTRA_OF_MODULE = {
    "pytorch_lightning": "train", "lightning": "train", "lightning_fabric": "train", "torchmetrics": "train",
    "jsonargparse": "train", "tensorboard": "train", "yaml": "train",
    "pycolmap": "sfm",
    "open3d": "pointcloud", "scipy": "pointcloud",
    "skimage": "dev",
}
EXIT_INTERRUPTED = 130  # 128 + SIGINT, the shell convention

# errno values that mean "the environment refused", not "the program is wrong"
_ENVIRONMENT_ERRNOS = {
    errno.ENOSPC: "no space left on device",
    errno.EROFS: "read-only file system",
    errno.EDQUOT: "disk quota exceeded",
    errno.EACCES: "permission denied",
    errno.EPERM: "operation not permitted",
    errno.EMFILE: "too many open files",
    errno.ENAMETOOLONG: "file name too long",
    errno.ELOOP: "too many levels of symbolic links",
}


def _error(msg: str, code: int = EXIT_USER_ERROR) -> int:
    line = " ".join(str(msg).split())  # one line, whatever the message held
    print(f"rmvsnet: error: {line}", file=sys.stderr)
    return code


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    debug = "--debug" in argv
    if debug:
        argv.remove("--debug")
    if argv and argv[0] in LIGHTNING_COMMANDS:
        return _guard(lambda: _lightning(argv), debug)
    parser, modules = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as e:  # usage error (argparse printed it) or --help: return, do not exit
        return _exit_code(e)
    if args.command is None:
        parser.print_help()
        return EXIT_USER_ERROR
    return _guard(lambda: modules[args.command].run(args), debug)


def build_parser() -> tuple[argparse.ArgumentParser, dict]:
    """The ``rmvsnet`` parser (every subcommand with the same help formatter) and subcommand -> module."""
    parser = ArgumentParser(
        prog="rmvsnet",
        formatter_class=HelpFormatter,
        description="R-MVSNet multi-view stereo: depth maps, refinement, fusion, evaluation, training.",
        epilog="Training: rmvsnet fit|validate|test|predict --config synthetic (LightningCLI; --config takes a YAML "
        f"file or a packaged config: {', '.join(available_configs())}). Add --debug to any command for tracebacks.",
    )
    parser.add_argument("--version", action="version", version=f"rmvsnet {package_version()}")
    # one help formatter for every subcommand: each default shown once, as "(default: X)"
    sub = parser.add_subparsers(dest="command", metavar="COMMAND",
                                parser_class=functools.partial(ArgumentParser, formatter_class=HelpFormatter))
    modules = {}
    for name, modname in COMMANDS.items():
        try:
            mod = importlib.import_module(modname)
        except ModuleNotFoundError as e:
            if e.name != modname:
                raise
            continue
        modules[name] = mod
        mod.add_parser(sub)
    for name in LIGHTNING_COMMANDS:
        sub.add_parser(name, help=f"LightningCLI {name} (see rmvsnet {name} --help)", add_help=False)
    return parser, modules


def package_version() -> str:
    """The installed distribution's version (package metadata), else ``rmvsnet.__version__`` (a source tree
    on ``sys.path`` without an install).

    Example:
        >>> import rmvsnet
        >>> package_version() == rmvsnet.__version__
        True
    """
    try:
        return importlib.metadata.version("rmvsnet")
    except importlib.metadata.PackageNotFoundError:
        from rmvsnet import __version__

        return __version__


def _exit_code(e: SystemExit) -> int:
    if e.code is None:
        return 0
    if isinstance(e.code, int):
        return e.code
    print(e.code, file=sys.stderr)
    return EXIT_USER_ERROR


def user_error_message(exc: BaseException) -> str | None:
    """The one-line message for a user error, or None when ``exc`` is an internal bug.

    Example:
        >>> user_error_message(InputError("empty file; expected N", path="s/pair.txt"))
        's/pair.txt: empty file; expected N'
        >>> user_error_message(FileNotFoundError(2, "No such file or directory", "s/a.ply"))
        's/a.ply: file not found'
        >>> user_error_message(ModuleNotFoundError("No module named 'pycolmap'", name="pycolmap"))
        "this command needs pycolmap, which is not installed; expected it from: pip install 'rmvsnet[sfm]'"
        >>> user_error_message(ZeroDivisionError("division by zero")) is None
        True
    """
    if isinstance(exc, InputError):
        return str(exc)
    if isinstance(exc, ModuleNotFoundError) and (exc.name or "").split(".")[0] in EXTRA_OF_MODULE:
        module = exc.name.split(".")[0]
        return (f"this command needs {module}, which is not installed; expected it from: "
                f"pip install 'rmvsnet[{EXTRA_OF_MODULE[module]}]'")
    if isinstance(exc, argparse.ArgumentError):  # jsonargparse with exit_on_error=False
        return f"{exc}; see --help"
    if is_out_of_memory(exc):
        return memory_error_message(exc)
    if isinstance(exc, OSError):
        name = exc.filename if exc.filename is not None else None
        prefix = f"{os.fspath(name)}: " if name is not None else ""
        if isinstance(exc, FileNotFoundError):
            return f"{prefix}file not found"
        if isinstance(exc, IsADirectoryError):
            return f"{prefix}is a directory; expected a file"
        if isinstance(exc, NotADirectoryError):
            return f"{prefix}a part of this path is not a directory; expected a folder"
        if isinstance(exc, PermissionError):
            return f"{prefix}permission denied; expected a readable input / writable output"
        if exc.errno in _ENVIRONMENT_ERRNOS:
            return f"{prefix}{_ENVIRONMENT_ERRNOS[exc.errno]}"
    return None


def _print_notices(show: Callable) -> Callable:
    """A ``warnings.showwarning`` that prints a :class:`RunNotice` as one line and hands others to ``show``."""

    def showwarning(message, category, filename, lineno, file=None, line=None):
        if issubclass(category, RunNotice):
            print(f"rmvsnet: warning: {' '.join(str(message).split())}", file=sys.stderr)
        else:
            show(message, category, filename, lineno, file, line)

    return showwarning


def _guard(fn: Callable[[], int | None], debug: bool) -> int:
    """Run a command; user errors become one line on stderr and exit code 2 (module docstring)."""
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("always", RunNotice)
            warnings.showwarning = _print_notices(warnings.showwarning)
            rc = fn()
        return 0 if rc is None else int(rc)
    except KeyboardInterrupt:
        if debug:
            raise
        return _error("interrupted; completed outputs are kept and a re-run resumes", EXIT_INTERRUPTED)
    except BrokenPipeError:  # `rmvsnet ... | head`: the reader left; nothing to report
        try:
            sys.stdout = open(os.devnull, "w")  # noqa: SIM115 - keep interpreter shutdown quiet
        except OSError:
            pass
        return 1
    except SystemExit as e:  # LightningCLI/jsonargparse usage errors print their own usage, then exit
        return _exit_code(e)
    except Exception as e:
        msg = user_error_message(e)
        if msg is None or debug:
            raise
        return _error(msg)


def _lightning(argv: list[str]) -> int:
    from rmvsnet.configs import resolve_args

    argv = resolve_args(argv)  # a bad --config name fails here, before Lightning is imported
    from rmvsnet.lightning.cli import run_lightning_cli

    return run_lightning_cli(argv)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
