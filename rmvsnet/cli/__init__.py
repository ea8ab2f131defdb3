"""The ``rmvsnet`` command. It only parses and calls: each subcommand lives in its own module
(``rmvsnet/cli/<name>.py``) exposing ``add_parser(subparsers)`` and ``run(args) -> int``.

User errors (:class:`rmvsnet.errors.InputError`, missing files) become one line on stderr,
``rmvsnet: error: <file>: <what is wrong; what was expected>``, and exit code 2; ``--debug``
shows the traceback. Internal bugs keep their traceback.
"""

from __future__ import annotations

import argparse
import importlib
import sys

from rmvsnet.errors import InputError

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
}
LIGHTNING_COMMANDS = ("fit", "validate", "test", "predict")


def _error(msg: str) -> int:
    print(f"rmvsnet: error: {msg}", file=sys.stderr)
    return 2


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    debug = "--debug" in argv
    if debug:
        argv.remove("--debug")
    if argv and argv[0] in LIGHTNING_COMMANDS:
        return _guard(lambda: _lightning(argv), debug)
    parser = argparse.ArgumentParser(
        prog="rmvsnet",
        description="R-MVSNet multi-view stereo: depth maps, refinement, fusion, evaluation, training.",
        epilog="Training: rmvsnet fit|validate|test|predict --config configs/synthetic.yaml (LightningCLI). "
        "Add --debug to any command for tracebacks.",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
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
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return 2
    return _guard(lambda: modules[args.command].run(args), debug)


def _guard(fn, debug: bool) -> int:
    try:
        rc = fn()
        return 0 if rc is None else int(rc)
    except InputError as e:
        if debug:
            raise
        return _error(str(e))
    except FileNotFoundError as e:
        if debug:
            raise
        return _error(f"{e.filename}: file not found")
    except KeyboardInterrupt:
        return _error("interrupted; completed outputs are kept and a re-run resumes")


def _lightning(argv: list[str]) -> int:
    from rmvsnet.lightning.cli import run_lightning_cli

    return run_lightning_cli(argv)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
